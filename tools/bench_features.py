"""Frames/s of ``openh-kin features`` next to decode-only frames/s, in one run.

Writes a small synthetic main cohort (or reads ``--root``), then times over the same episodes:

* decode only: every frame through :class:`openh_kin.io.video.VideoReader`'s sequential
  iterator;
* ``pixels``: :func:`openh_kin.features.extract_features` with the weight-free backbone;
* ``dinov3`` tiny: a randomly initialised ``DINOv3ViTModel`` (hidden 192, 4 layers, 3 heads,
  patch 16; no download);
* on CUDA (``--device cuda``) also a ViT-L/16-sized random config (hidden 1024, 24 layers,
  16 heads, MLP 4096, 4 register tokens) in bfloat16.

    python tools/bench_features.py --episodes 4 --frames 60 --resolution 320x180
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _dinov3(size: str) -> Any:
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    if size == "tiny":
        cfg = DINOv3ViTConfig(
            hidden_size=192,
            num_hidden_layers=4,
            num_attention_heads=3,
            intermediate_size=768,
            patch_size=16,
            num_register_tokens=4,
        )
    else:  # ViT-L/16 as DINOv3 ViT-L
        cfg = DINOv3ViTConfig(
            hidden_size=1024,
            num_hidden_layers=24,
            num_attention_heads=16,
            intermediate_size=4096,
            patch_size=16,
            num_register_tokens=4,
        )
    import torch

    torch.manual_seed(0)
    return DINOv3ViTModel(cfg).eval()  # type: ignore[no-untyped-call]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--root", help="existing root with a main cohort (default: synthesise one)")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--resolution", default="320x180", help="synthetic video WxH")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    args = ap.parse_args()

    import torch

    from openh_kin.features import extract_features
    from openh_kin.io.lerobot import LeafReader
    from openh_kin.perception.pipeline import cohort_episodes

    if args.threads:
        torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench-features-"))
    root = Path(args.root) if args.root else tmp / "root"
    if not args.root:
        from openh_kin.synth import make_cohort

        w, h = (int(v) for v in args.resolution.split("x"))
        make_cohort(
            root,
            "main",
            episodes=args.episodes,
            seed=0,
            resolution=(w, h),
            codec="libx264",
            episode_frames=(args.frames, args.frames),
            gap_share=0.0,
        )
    eps = cohort_episodes(root, "main")[0][: args.episodes]
    keys = [e.key for e in eps]
    rows: list[dict[str, Any]] = []

    t0 = time.perf_counter()
    n = 0
    for e in eps:
        with LeafReader(e.leaf_dir).open_video(e.episode_index, e.camera_key) as v:
            for _ in v:
                n += 1
    dt = time.perf_counter() - t0
    rows.append({"what": "decode only", "frames": n, "s": dt, "fps": n / dt})

    def run(name: str, **kw: Any) -> None:
        out = tmp / f"{name}.h5"
        t = time.perf_counter()
        extract_features(
            root,
            "main",
            out,
            keys=keys,
            progress=False,
            batch_size=args.batch_size,
            device=args.device,
            force=True,
            **kw,
        )
        d = time.perf_counter() - t
        rows.append({"what": name, "frames": n, "s": d, "fps": n / d})

    run("pixels 72x128 patch 8", backbone="pixels")
    run("dinov3 tiny 224x400", backbone="dinov3", model=_dinov3("tiny"))
    if args.device.startswith("cuda"):
        run("dinov3 ViT-L/16 random bf16 224x400", backbone="dinov3", model=_dinov3("large"))
    dev = args.device
    if dev.startswith("cuda"):
        dev += f" ({torch.cuda.get_device_name()})"
    print(f"device {dev}, torch threads {torch.get_num_threads()}, {len(eps)} episodes")
    print("| extraction | frames | seconds | frames/s |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['what']} | {r['frames']} | {r['s']:.2f} | {r['fps']:.1f} |")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
