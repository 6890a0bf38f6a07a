"""SAM 3 and Depth Anything adapters on tiny randomly initialised models (no download).

These check shapes and plumbing, not quality. Skipped when ``transformers`` (with the model
classes) is not installed. Importing ``transformers`` alone takes 5-15 s here, so the model
tests are marked ``slow`` (and the CUDA one ``gpu``); the missing-dependency test always runs.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from openh_kin.errors import MissingDependencyError
from openh_kin.perception.depth import DepthAnythingSource, make_depth_source
from openh_kin.perception.segmenters import EpisodeRef, Sam3Segmenter, make_segmenter


def need_transformers() -> None:
    tf = pytest.importorskip("transformers")
    if not hasattr(tf, "Sam3Model") or not hasattr(tf, "DepthAnythingForDepthEstimation"):
        pytest.skip(f"transformers {tf.__version__} has no Sam3Model or Depth Anything")


def tiny_sam3() -> tuple[Any, Any]:
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, Sam3Config, Sam3Model
    from transformers.models.sam3.configuration_sam3 import (
        Sam3DETRDecoderConfig,
        Sam3DETREncoderConfig,
        Sam3GeometryEncoderConfig,
        Sam3MaskDecoderConfig,
        Sam3VisionConfig,
        Sam3ViTConfig,
    )

    vit = Sam3ViTConfig(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=4,
        intermediate_size=64,
        image_size=224,
        patch_size=14,
        window_size=8,
        global_attn_indexes=[0, 1],
    )
    cfg = Sam3Config(
        vision_config=Sam3VisionConfig(
            backbone_config=vit, fpn_hidden_size=32, scale_factors=[2.0, 1.0]
        ),
        text_config={
            "vocab_size": 64,
            "hidden_size": 32,
            "intermediate_size": 64,
            "projection_dim": 32,
            "num_hidden_layers": 1,
            "num_attention_heads": 4,
            "max_position_embeddings": 32,
            "eos_token_id": 1,
            "bos_token_id": 0,
            "pad_token_id": 1,
        },
        geometry_encoder_config=Sam3GeometryEncoderConfig(
            hidden_size=32,
            num_layers=1,
            num_attention_heads=4,
            intermediate_size=64,
            mask_fuser_hidden_size=32,
            mask_fuser_num_layers=1,
        ),
        detr_encoder_config=Sam3DETREncoderConfig(
            hidden_size=32, num_layers=1, num_attention_heads=4, intermediate_size=64
        ),
        detr_decoder_config=Sam3DETRDecoderConfig(
            hidden_size=32, num_layers=1, num_queries=5, num_attention_heads=4, intermediate_size=64
        ),
        mask_decoder_config=Sam3MaskDecoderConfig(hidden_size=32, num_upsampling_stages=2),
    )
    import torch

    torch.manual_seed(0)
    model = Sam3Model(cfg)
    vocab = {"<s>": 0, "</s>": 1, "[UNK]": 2, "surgical": 3, "instrument": 4, "wrist": 5}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=tok, bos_token="<s>", eos_token="</s>", pad_token="</s>",
        unk_token="[UNK]", model_max_length=32,
    )  # fmt: skip
    return model, tokenizer


def tiny_depth_anything() -> Any:
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    backbone = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=4,
        intermediate_size=64,
        image_size=56,
        patch_size=14,
        out_features=["stage1", "stage2"],
        reshape_hidden_states=False,
    )
    cfg = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=32,
        patch_size=14,
        neck_hidden_sizes=[16, 32],
        fusion_hidden_size=16,
        head_hidden_size=8,
        reassemble_factors=[2, 1],
    )
    import torch

    torch.manual_seed(0)
    return DepthAnythingForDepthEstimation(cfg)


FRAMES = [np.random.default_rng(i).integers(0, 255, (90, 160, 3), dtype=np.uint8) for i in range(3)]


def check_instances(batch: list[list[Any]]) -> None:
    assert len(batch) == len(FRAMES)
    for insts in batch:
        for i in insts:
            assert i.mask.shape == (90, 160) and i.mask.dtype == bool and i.mask.any()
            assert 0.0 <= i.score <= 1.0


@pytest.mark.slow
def test_sam3_from_objects_and_from_a_local_folder(tmp_path: Path) -> None:
    need_transformers()
    model, tok = tiny_sam3()
    seg = Sam3Segmenter(model=model, tokenizer=tok, threshold=0.0, image_size=224, batch_size=2)
    seg.begin_episode(EpisodeRef("l/episode_000000", "l", tmp_path, 0, 3, (160, 90)))
    batch = seg.segment_batch(FRAMES, [0, 1, 2])
    check_instances(batch)
    assert sum(len(b) for b in batch) > 0  # threshold 0 keeps the random queries
    # part prompts give part maps inside each instance
    seg_p = Sam3Segmenter(
        model=model,
        tokenizer=tok,
        threshold=0.0,
        image_size=224,
        part_prompts={"wrist": "wrist"},
    )
    for insts in seg_p.segment_batch(FRAMES[:1], [0]):
        for i in insts:
            assert i.parts is not None and set(np.unique(i.parts[i.mask])) <= {1, 2}
    # saved weights + preprocessor settings, loaded through make_segmenter by path
    folder = tmp_path / "sam3-tiny"
    model.save_pretrained(folder)
    tok.save_pretrained(folder)
    (folder / "preprocessor_config.json").write_text(
        json.dumps({"size": {"height": 224, "width": 224}, "image_mean": [0.5] * 3}),
        encoding="utf-8",
    )
    loaded = make_segmenter("sam3", weights=str(folder), threshold=0.0)
    assert isinstance(loaded, Sam3Segmenter) and loaded.image_size == 224
    assert loaded.parameters()["weights"] == str(folder)
    check_instances(loaded.segment_batch(FRAMES, [0, 1, 2]))


@pytest.mark.slow
def test_depth_anything_from_a_local_folder(tmp_path: Path) -> None:
    need_transformers()
    model = tiny_depth_anything()
    folder = tmp_path / "da-tiny"
    model.save_pretrained(folder)
    (folder / "preprocessor_config.json").write_text(
        json.dumps({"size": {"height": 56, "width": 56}, "ensure_multiple_of": 14}),
        encoding="utf-8",
    )
    src = make_depth_source("depth-anything", weights=str(folder), batch_size=2)
    assert isinstance(src, DepthAnythingSource) and src.relative
    assert src.input_size(160, 90) == (112, 56)  # aspect kept, both >= 56, multiples of 14
    d = src.depth_batch(FRAMES, [0, 1, 2])
    assert d is not None and d.shape == (3, 90, 160) and d.dtype == np.float32
    assert np.isfinite(d).all() and (d > 0).all()


def test_missing_transformers_is_a_missing_dependency(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "transformers", None)
    with pytest.raises(MissingDependencyError, match=r"openh-kin\[vision\]"):
        make_segmenter("sam3", weights="some/model")
    with pytest.raises(MissingDependencyError, match="transformers"):
        make_depth_source("depth-anything", weights="some/model")


@pytest.mark.gpu
def test_adapters_run_one_batch_on_cuda() -> None:
    import torch

    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    need_transformers()
    model, tok = tiny_sam3()
    seg = Sam3Segmenter(model=model, tokenizer=tok, threshold=0.0, image_size=224, device="cuda")
    check_instances(seg.segment_batch(FRAMES, [0, 1, 2]))
    src = DepthAnythingSource(model=tiny_depth_anything(), device="cuda", size=56)
    d = src.depth_batch(FRAMES, [0, 1, 2])
    assert d is not None and d.shape == (3, 90, 160) and np.isfinite(d).all()
