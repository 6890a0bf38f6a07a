"""openh_kin.io.video.probe: codec, size, rate and frame count without decoding."""

from __future__ import annotations

from pathlib import Path

import av
import pytest
from video_helpers import CODECS, EXPECTED_CODEC_NAME, H, W, smooth

from openh_kin.errors import DatasetNotFoundError, VideoError
from openh_kin.io.video import (
    encode_video,
    probe_video,
)


@pytest.mark.parametrize("codec", CODECS)
def test_probe_video_fields(tmp_path: Path, codec: str) -> None:
    path = tmp_path / "v.mp4"
    info = encode_video(path, [smooth(i) for i in range(12)], fps=15, codec=codec)
    assert info == probe_video(path)
    assert info.path == path
    assert info.codec == EXPECTED_CODEC_NAME[codec]
    assert (info.width, info.height) == (W, H)
    assert info.fps == 15.0
    assert info.n_frames == 12
    assert info.pix_fmt == "yuv420p"
    assert info.duration_s == pytest.approx(12 / 15)


def test_probe_video_counts_packets_without_container_count(tmp_path: Path) -> None:
    # Matroska records no frame count: probe_video must demux to count.
    path = tmp_path / "v.mkv"
    encode_video(path, [smooth(i) for i in range(9)], fps=30, codec="mpeg4")
    with av.open(str(path)) as c:
        assert c.streams.video[0].frames == 0
    assert probe_video(path).n_frames == 9


def test_probe_video_missing_and_garbage(tmp_path: Path) -> None:
    with pytest.raises(DatasetNotFoundError, match="nope.mp4 does not exist"):
        probe_video(tmp_path / "nope.mp4")
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video at all" * 10)
    with pytest.raises(VideoError, match=r"cannot open .*bad.mp4.*truncated or not a video"):
        probe_video(bad)
