"""Pre-encoded episode videos: workers encode, the writer checks and places them."""

from __future__ import annotations

from dataclasses import replace

import pytest
from factories import synthetic_episode, synthetic_frames
from leaf_helpers import CAM, VERSIONS

from openh_kin.errors import (
    FormatError,
)
from openh_kin.io.lerobot import LeafReader, LeafWriter


@pytest.mark.parametrize("version", VERSIONS)
def test_pre_encoded_videos_equal_frames_given(tmp_path, version):
    lengths = [9, 14, 11]
    eps = [synthetic_episode(n, seed=i, index=i) for i, n in enumerate(lengths)]
    frames = [synthetic_frames(n, (32, 48), seed=i) for i, n in enumerate(lengths)]
    kw = {"version": version, "cameras": {CAM: (32, 48)}, "codec": "mpeg4"}
    with LeafWriter(tmp_path / "a" / "leaf", **kw) as w:
        for ep, fr in zip(eps, frames, strict=True):
            w.add_episode(ep, frames={CAM: fr})
    with LeafWriter(tmp_path / "b" / "leaf", **kw) as w:
        spec = w.video_spec(CAM)
        # as a worker would: encode into the writer's staging area, out of order
        encoded = {
            i: spec.encode(w.incoming_path(CAM, i), iter(frames[i]), n_frames=lengths[i])
            for i in (2, 0, 1)
        }
        assert all(str(w._stage) in str(v.path) for v in encoded.values())
        for i, ep in enumerate(eps):
            w.add_episode(ep, videos={CAM: encoded[i]})
    a, b = tmp_path / "a" / "leaf", tmp_path / "b" / "leaf"
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files_a == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for rel in files_a:  # same encoder, same frames: every file is byte-identical
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert not any(p.name.startswith(".") for p in b.rglob("*"))


def test_pre_encoded_video_checks(tmp_path):
    from openh_kin.io.leaf_videos import EncodedVideo, VideoSpec
    from openh_kin.io.video import encode_video

    ep = synthetic_episode(10, seed=1)
    fr = synthetic_frames(10, (32, 48), seed=1)
    w = LeafWriter(tmp_path / "leaf", cameras={CAM: (32, 48)}, codec="mpeg4")
    spec = w.video_spec(CAM)
    good = spec.encode(tmp_path / "good.mp4", fr, n_frames=10)
    with pytest.raises(FormatError, match="given both frames and a pre-encoded video"):
        w.add_episode(ep, frames={CAM: fr}, videos={CAM: good})
    with pytest.raises(FormatError, match="videos for unknown cameras"):
        w.add_episode(ep, videos={"observation.images.other": good})
    other = VideoSpec(CAM, 30.0, 32, 48, "libsvtav1")
    with pytest.raises(FormatError, match="encode it with writer.video_spec"):
        w.add_episode(ep, videos={CAM: replace(good, spec=other)})
    with pytest.raises(FormatError, match="9 frames for an episode of 10 rows"):
        w.add_episode(ep, videos={CAM: replace(good, n_frames=9)})
    fast = tmp_path / "fast.mp4"  # 60 fps: two frames per 1/30 s period
    encode_video(fast, fr, fps=60, codec="mpeg4")
    with pytest.raises(FormatError, match="cannot be read.*both map to episode frame"):
        w.add_episode(ep, videos={CAM: replace(good, path=fast)})
    short = tmp_path / "short.mp4"
    encode_video(short, fr[:8], fps=30, codec="mpeg4")
    with pytest.raises(FormatError, match="holds 8 frames on the 1/fps grid"):
        w.add_episode(ep, videos={CAM: replace(good, path=short)})
    with pytest.raises(FormatError, match="expected an EncodedVideo"):
        w.add_episode(ep, videos={CAM: str(good.path)})  # type: ignore[dict-item]
    with pytest.raises(FormatError, match=r"frame 3 has shape \(32, 47, 3\)"):
        spec.encode(tmp_path / "bad.mp4", [*fr[:3], fr[3][:, :47]], n_frames=10)
    with pytest.raises(FormatError, match="8 frames given for 10 rows"):
        spec.encode(tmp_path / "bad.mp4", fr[:8], n_frames=10)
    assert not (tmp_path / "bad.mp4").exists()
    assert w.add_episode(ep, videos={CAM: good}) == 0  # nothing was written by the failures
    assert not good.path.exists()  # moved into the leaf
    assert isinstance(good, EncodedVideo)
    w.incoming_path(CAM, 5).write_bytes(b"a worker's leftover")
    info = w.close()
    assert info.total_episodes == 1
    assert not any(p.name.startswith(".") for p in (tmp_path / "leaf").rglob("*"))
    r = LeafReader(tmp_path / "leaf")
    assert r.check_videos() == {}
    with pytest.raises(FormatError, match="no camera 'nope'"):
        LeafWriter(tmp_path / "x", cameras={CAM: (32, 48)}).video_spec("nope")


def test_abort_removes_pre_encoded_videos(tmp_path):
    with (
        pytest.raises(RuntimeError, match="boom"),
        LeafWriter(tmp_path / "leaf", cameras={CAM: (32, 48)}, codec="mpeg4") as w,
    ):
        spec = w.video_spec(CAM)
        spec.encode(w.incoming_path(CAM, 0), synthetic_frames(5, (32, 48)), n_frames=5)
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
