"""openh_kin.io.video.writer: encoding with exact times, atomic files, stream-copy joins."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest
from video_helpers import (
    CODECS,
    EXPECTED_CODEC_NAME,
    MAE_BOUND,
    H,
    W,
    frame_id,
    id_frame,
    smooth,
    write_raw,
)

from openh_kin.errors import DatasetNotFoundError, OutputExistsError, VideoError
from openh_kin.io.video import (
    VideoReader,
    VideoWriter,
    concat_videos,
    encode_video,
)


@pytest.mark.parametrize("codec", CODECS)
def test_round_trip_close_to_input_and_exact_pts(tmp_path: Path, codec: str) -> None:
    frames = np.stack([smooth(i) for i in range(30)])
    path = tmp_path / "v.mp4"
    encode_video(path, frames, fps=30, codec=codec)
    with VideoReader(path, fps=30) as r:
        assert len(r) == 30
        assert r.shape == (H, W, 3)
        got = r.read(range(30))
    assert got.dtype == np.uint8
    assert got.shape == (30, H, W, 3)
    err = np.abs(got.astype(int) - frames.astype(int)).mean(axis=(1, 2, 3))
    assert err.max() < MAE_BOUND
    # Specificity: each decoded frame is much closer to its own input than to a neighbour's.
    shifted = np.abs(got[1:].astype(int) - frames[:-1].astype(int)).mean(axis=(1, 2, 3))
    assert np.all(shifted > 2 * err[1:])
    # pts oracle: decode with PyAV directly, not through VideoReader.
    with av.open(str(path)) as c:
        times = [float(f.pts * f.time_base) for f in c.decode(video=0)]
    np.testing.assert_allclose(times, np.arange(30) / 30, rtol=0, atol=1e-6)
    np.testing.assert_allclose(r.timestamps_s, np.arange(30) / 30, rtol=0, atol=1e-6)


@pytest.mark.parametrize("fps", [15, 30.0, 30000 / 1001, 30.3785])
def test_fractional_and_integer_rates_keep_exact_times(tmp_path: Path, fps: float) -> None:
    path = tmp_path / "v.mp4"
    info = encode_video(path, [id_frame(i) for i in range(40)], fps=fps, codec="mpeg4")
    assert info.fps == pytest.approx(fps, rel=1e-9)
    with av.open(str(path)) as c:
        times = np.array([float(f.pts * f.time_base) for f in c.decode(video=0)])
    np.testing.assert_allclose(times, np.arange(40) / fps, rtol=0, atol=1e-6)
    r = VideoReader(path, fps=fps, tolerance_s=1e-4)  # lerobot's tolerance holds
    assert [frame_id(f) for f in r] == list(range(40))


@pytest.mark.parametrize("codec", CODECS)
@pytest.mark.parametrize("fps", [30, Fraction(30000, 1001)])
def test_concat_videos_is_a_lossless_join(tmp_path: Path, codec: str, fps: float) -> None:
    """Stream copy: every episode's window of the joined file decodes to the same pixels as
    the episode's own file, at from_timestamp = frames before / fps exactly."""
    lengths = [5, 1, 9, 4]
    parts = []
    for k, n in enumerate(lengths):
        parts.append(tmp_path / f"e{k}.mp4")
        encode_video(parts[-1], [id_frame(20 * k + i) for i in range(n)], fps=fps, codec=codec)
    out = tmp_path / "joined.mp4"
    info = concat_videos(parts, out, fps=fps)
    assert info.n_frames == sum(lengths) and info.codec == EXPECTED_CODEC_NAME[codec]
    before = 0
    for part, n in zip(parts, lengths, strict=True):
        frm, to = (
            float(Fraction(before) / Fraction(fps)),
            float(Fraction(before + n) / Fraction(fps)),
        )
        with (
            VideoReader(part, fps=fps) as a,
            VideoReader(out, fps=fps, from_timestamp_s=frm, to_timestamp_s=to) as b,
        ):
            assert len(b) == n and b.missing == ()
            np.testing.assert_array_equal(np.stack(list(b)), a.read(list(range(n))))
            np.testing.assert_allclose(b.timestamps_s, frm + np.arange(n) / float(fps), atol=1e-9)
        before += n
    with VideoReader(out, fps=fps) as whole:
        ids = [frame_id(f) for f in whole]
    assert ids == [20 * k + i for k, n in enumerate(lengths) for i in range(n)]
    with pytest.raises(OutputExistsError):
        concat_videos(parts, out, fps=fps)


def test_concat_videos_refuses_what_it_cannot_join(tmp_path: Path) -> None:
    a, b, c = tmp_path / "a.mp4", tmp_path / "b.mp4", tmp_path / "c.mp4"
    encode_video(a, [id_frame(i) for i in range(4)], fps=30, codec="mpeg4")
    encode_video(b, [id_frame(i)[:32] for i in range(4)], fps=30, codec="mpeg4")  # 64x32
    encode_video(c, [id_frame(i) for i in range(4)], fps=30, codec="libsvtav1")
    out = tmp_path / "out.mp4"
    with pytest.raises(VideoError, match=r"b\.mp4 differs from .*a\.mp4 in height, codec header"):
        concat_videos([a, b], out, fps=30)
    with pytest.raises(VideoError, match="differs from .* in codec, codec header"):
        concat_videos([a, c], out, fps=30)
    late = tmp_path / "late.mp4"
    write_raw(late, [3, 4, 5])  # first frame at 0.1 s
    with pytest.raises(VideoError, match="does not start with a keyframe at time 0"):
        concat_videos([a, late], out, fps=30)
    holey = tmp_path / "holey.mp4"
    write_raw(holey, [0, 1, 3])
    with pytest.raises(VideoError, match="lacks frames 2 of its 1/fps grid"):
        concat_videos([holey], out, fps=30)
    with pytest.raises(VideoError, match="no input videos"):
        concat_videos([], out, fps=30)
    with pytest.raises(VideoError, match="unsupported file suffix '.avi'"):
        concat_videos([a], tmp_path / "out.avi", fps=30)
    with pytest.raises(DatasetNotFoundError):
        concat_videos([a, tmp_path / "nope.mp4"], out, fps=30)
    assert not out.exists()


def test_odd_size_is_refused(tmp_path: Path) -> None:
    with pytest.raises(
        VideoError, match=r"frame size 33x24 .* is odd.*yuv420p.*crop the frames to 32x24"
    ):
        VideoWriter(tmp_path / "v.mp4", fps=30, width=33, height=24)
    with pytest.raises(VideoError, match=r"32x25.*crop the frames to 32x24"):
        encode_video(tmp_path / "v.mp4", [np.zeros((25, 32, 3), np.uint8)], fps=30)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("frame", "text"),
    [
        (np.zeros((H, W, 3), np.float32), r"shape \(48, 64, 3\) and dtype float32"),
        (np.zeros((H, W, 4), np.uint8), r"shape \(48, 64, 4\) and dtype uint8"),
        (np.zeros((W, H, 3), np.uint8), r"shape \(64, 48, 3\)"),
    ],
)
def test_bad_frame_names_frame_number(tmp_path: Path, frame: np.ndarray, text: str) -> None:
    path = tmp_path / "v.mp4"
    w = VideoWriter(path, fps=30, width=W, height=H, codec="mpeg4")
    w.write(id_frame(0))
    w.write(id_frame(1))
    with pytest.raises(
        VideoError, match=r"frame 2 has " + text + r".*expected shape \(48, 64, 3\)"
    ):
        w.write(frame)
    with pytest.raises(VideoError, match="was aborted"):
        w.close()
    assert list(tmp_path.iterdir()) == []  # nothing left behind, not even the temp file


def test_refuses_to_overwrite_without_force(tmp_path: Path) -> None:
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(5)], fps=30, codec="mpeg4")
    before = path.read_bytes()
    with pytest.raises(OutputExistsError, match="v.mp4 already exists; pass --force"):
        encode_video(path, [id_frame(i) for i in range(8)], fps=30, codec="mpeg4")
    assert path.read_bytes() == before
    info = encode_video(path, [id_frame(i) for i in range(8)], fps=30, codec="mpeg4", force=True)
    assert info.n_frames == 8
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.mp4"]


def test_exception_inside_with_leaves_no_file(tmp_path: Path) -> None:
    path = tmp_path / "v.mp4"
    with (
        pytest.raises(RuntimeError, match="boom"),
        VideoWriter(path, fps=30, width=W, height=H, codec="libsvtav1") as w,
    ):
        w.write(id_frame(0))
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_writer_argument_errors(tmp_path: Path) -> None:
    with (
        pytest.raises(VideoError, match="no frames were written"),
        VideoWriter(tmp_path / "v.mp4", fps=30, width=W, height=H),
    ):
        pass
    with pytest.raises(VideoError, match="no frames given"):
        encode_video(tmp_path / "v.mp4", [], fps=30)
    with pytest.raises(VideoError, match="fps must be a positive finite number, got nan"):
        VideoWriter(tmp_path / "v.mp4", fps=float("nan"), width=W, height=H)
    with pytest.raises(VideoError, match="unsupported file suffix '.avi'"):
        VideoWriter(tmp_path / "v.avi", fps=30, width=W, height=H)
    with pytest.raises(VideoError, match="gop must be a positive integer, got 0"):
        VideoWriter(tmp_path / "v.mp4", fps=30, width=W, height=H, gop=0)
    with pytest.raises(VideoError, match="unsupported video codec 'prores'"):
        VideoWriter(tmp_path / "v.mp4", fps=30, width=W, height=H, codec="prores")
    assert list(tmp_path.iterdir()) == []


def test_encoder_rejecting_options_is_a_video_error(tmp_path: Path) -> None:
    path = tmp_path / "v.mp4"
    # the message names the options (PyAV 15's FFmpeg error text does not)
    with pytest.raises(
        VideoError, match=r"libsvtav1 failed on frame 0 \(64x48, yuv420p; options .*crf=100"
    ):
        encode_video(path, [id_frame(0)] * 3, fps=30, codec="libsvtav1", crf=100)
    assert list(tmp_path.iterdir()) == []
    info = encode_video(path, [id_frame(i) for i in range(3)], fps=30, codec="libsvtav1", threads=1)
    assert info.n_frames == 3


def test_gop_sets_keyframe_interval(tmp_path: Path) -> None:
    for gop in (2, 5):
        path = tmp_path / f"g{gop}.mp4"
        encode_video(path, [smooth(i) for i in range(20)], fps=30, codec="libsvtav1", gop=gop)
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            keys = [int(p.pts) // 512 for p in c.demux(s) if p.size and p.is_keyframe]
        assert keys == list(range(0, 20, gop))


def test_bad_arguments_are_argument_errors(tmp_path: Path) -> None:
    from openh_kin.errors import ArgumentError

    out = tmp_path / "v.mp4"
    for kwargs, message in [
        ({"width": -64}, "width must be a positive integer, got -64"),
        ({"height": 0}, "height must be a positive integer, got 0"),
        ({"fps": 0}, "fps must be a positive finite number"),
        ({"gop": 0}, "gop must be a positive integer"),
        ({"threads": 0}, "threads must be a positive integer or None"),
        ({"codec": "prores"}, "unsupported video codec 'prores'"),
        ({"pix_fmt": "nope"}, "unknown pixel format 'nope'"),
    ]:
        args = {"fps": 30, "width": W, "height": H, **kwargs}
        with pytest.raises(ArgumentError, match=message) as info:
            VideoWriter(out, **args)
        assert isinstance(info.value, VideoError)  # the class it had before
    with pytest.raises(ArgumentError, match="no input videos"):
        concat_videos([], out, fps=30)
    with pytest.raises(ArgumentError, match="no frames given"):
        encode_video(out, [], fps=30)
    assert list(tmp_path.iterdir()) == []
