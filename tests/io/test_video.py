"""Tests for openh_kin.io.video: tiny real videos written with PyAV into tmp_path."""

from __future__ import annotations

import pickle
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from openh_kin.errors import DatasetNotFoundError, OutputExistsError, VideoError
from openh_kin.io import video as vid
from openh_kin.io.video import (
    VideoReader,
    VideoWriter,
    check_frame_count,
    concat_videos,
    encode_video,
    probe_video,
    resolve_encoder,
)

H, W = 48, 64
CODECS = ["libsvtav1", "h264", "mpeg4"]
EXPECTED_CODEC_NAME = {"libsvtav1": "av1", "h264": "h264", "mpeg4": "mpeg4"}
# Per-frame mean absolute error on the smooth pattern, measured at 64x48 / 30 frames with the
# default settings: AV1 max 3.17, H.264 max 3.21, MPEG-4 max 2.76 (grey levels 0-255).
MAE_BOUND = 5.0


def smooth(i: int, h: int = H, w: int = W) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    r = 128 + 80 * np.sin(2 * np.pi * (xx / w + i / 40))
    g = 128 + 80 * np.cos(2 * np.pi * (yy / h - i / 40))
    b = 96 + 64 * np.sin(2 * np.pi * (xx + yy) / (w + h))
    return np.clip(np.stack([r, g, b], -1), 0, 255).round().astype(np.uint8)


def id_frame(i: int, h: int = H, w: int = W) -> np.ndarray:
    """Grey blocks in a 2x4 grid; block b is white when bit b of ``i`` is set."""
    f = np.zeros((h, w, 3), np.uint8)
    bh, bw = h // 2, w // 4
    for b in range(8):
        if (i >> b) & 1:
            r, c = divmod(b, 4)
            f[r * bh : (r + 1) * bh, c * bw : (c + 1) * bw] = 255
    return f


def frame_id(f: np.ndarray) -> int:
    h, w = f.shape[:2]
    bh, bw = h // 2, w // 4
    i = 0
    for b in range(8):
        r, c = divmod(b, 4)
        block = f[r * bh + 3 : (r + 1) * bh - 3, c * bw + 3 : (c + 1) * bw - 3]
        if block.mean() > 128:
            i |= 1 << b
    return i


def write_raw(path: Path, pts_list: list[int], *, rate: int = 30, tick: Fraction | None = None):
    """Write frames with explicit pts via PyAV directly (no VideoWriter), mpeg4."""
    tb = tick or Fraction(1, rate)
    with av.open(str(path), "w") as c:
        s = c.add_stream("mpeg4", rate=rate)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.codec_context.time_base = tb
        for k, p in enumerate(pts_list):
            fr = av.VideoFrame.from_ndarray(id_frame(k), format="rgb24")
            fr.pts, fr.time_base = p, tb
            for pkt in s.encode(fr):
                c.mux(pkt)
        for pkt in s.encode(None):
            c.mux(pkt)


# --- encoders and probing --------------------------------------------------------------------


def test_resolve_encoder_names() -> None:
    assert resolve_encoder("libsvtav1") == "libsvtav1"
    assert resolve_encoder("av1") == "libsvtav1"
    assert resolve_encoder("h264") in ("libx264", "libopenh264")
    assert resolve_encoder("mpeg4") == "mpeg4"
    with pytest.raises(VideoError, match=r"unsupported video codec 'vp9'.*libsvtav1"):
        resolve_encoder("vp9")


def test_resolve_encoder_falls_back_and_reports(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(vid, "_encoder_exists", lambda name: name == "libaom-av1")
    assert resolve_encoder("libsvtav1") == "libaom-av1"
    monkeypatch.setattr(vid, "_encoder_exists", lambda name: name == "mpeg4")
    with pytest.raises(VideoError, match=r"no encoder for 'libsvtav1'.*libaom-av1.*\['mpeg4'\]"):
        resolve_encoder("libsvtav1")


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


# --- round trips -----------------------------------------------------------------------------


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


# --- frame identity and random access -------------------------------------------------------


@pytest.mark.parametrize("codec", CODECS)
@pytest.mark.parametrize("gop", [None, 7])
def test_read_returns_requested_frames_in_order(tmp_path: Path, codec: str, gop: int | None):
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(40)], fps=30, codec=codec, gop=gop)
    r = VideoReader(path, fps=30)
    assert [frame_id(f) for f in r.read([7, 2, 9])] == [7, 2, 9]
    assert [frame_id(f) for f in r.read(np.array([39, 0, 39, 20]))] == [39, 0, 39, 20]
    perm = np.random.default_rng(0).permutation(40)
    assert [frame_id(f) for f in r.read(perm)] == perm.tolist()
    assert r.read([]).shape == (0, H, W, 3)


class SeekSpy:
    """Stands in for a reader's container and records every seek offset."""

    def __init__(self, reader: VideoReader) -> None:
        self.container, _ = reader._ensure_open()
        self.seeks: list[int] = []

    def __getattr__(self, name: str):
        return getattr(self.container, name)

    def seek(self, offset: int, **kw):
        self.seeks.append(offset)
        return self.container.seek(offset, **kw)


def spy_on(reader: VideoReader, monkeypatch: pytest.MonkeyPatch) -> SeekSpy:
    spy = SeekSpy(reader)
    monkeypatch.setattr(reader, "_container", spy)
    return spy


def test_sorted_requests_share_seeks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(40)], fps=30, codec="h264", gop=10)
    r = VideoReader(path, fps=30)
    spy = spy_on(r, monkeypatch)
    out = r.read([3, 1, 5, 8, 12, 15, 33])
    assert [frame_id(f) for f in out] == [3, 1, 5, 8, 12, 15, 33]
    # Keyframes every 10 frames (pts step 512). 8 -> 12 decodes on (3 frames between, seeking
    # would decode 2 from keyframe 10 plus the seek cost); 15 -> 33 seeks to keyframe 30.
    assert spy.seeks == [0, 30 * 512]
    # The next request continues where the last one stopped: no seek.
    assert [frame_id(f) for f in r.read([34, 36])] == [34, 36]
    assert spy.seeks == [0, 30 * 512]
    # Going backwards needs a seek.
    assert [frame_id(f) for f in r.read([2])] == [2]
    assert spy.seeks == [0, 30 * 512, 0]


def test_increasing_single_reads_do_not_seek(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(30)], fps=30, codec="libsvtav1")  # gop 2
    r = VideoReader(path, fps=30)
    spy = spy_on(r, monkeypatch)
    assert [frame_id(r.read([i])[0]) for i in range(30)] == list(range(30))
    assert spy.seeks == [0]


def test_read_during_iteration(tmp_path: Path) -> None:
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(30)], fps=30, codec="h264", gop=8)
    r = VideoReader(path, fps=30)
    got = []
    for k, f in enumerate(r):
        got.append(frame_id(f))
        if k == 10:
            assert [frame_id(g) for g in r.read([25, 3])] == [25, 3]
    assert got == list(range(30))


def test_seek_landing_after_target_retries_from_start(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Simulate an index that sends the seek past the wanted frame.
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(30)], fps=30, codec="h264", gop=5)
    r = VideoReader(path, fps=30)
    spy = spy_on(r, monkeypatch)
    monkeypatch.setattr(r, "_keyframe_at_or_before", lambda pts: pts + 5 * 512)
    assert [frame_id(f) for f in r.read([12])] == [12]
    assert spy.seeks == [17 * 512, 0]


def test_reordered_frames_h264_bframes(tmp_path: Path) -> None:
    # x264 "medium" uses B-frames: decode order != presentation order, negative dts.
    path = tmp_path / "v.mp4"
    with VideoWriter(path, fps=30, width=W, height=H, codec="h264", preset="medium", gop=12) as w:
        for i in range(50):
            w.write(id_frame(i))
    with av.open(str(path)) as c:
        pkts = [(p.pts, p.dts) for p in c.demux(video=0) if p.size]
    assert any(p != d for p, d in pkts)  # really reordered
    r = VideoReader(path, fps=30)
    assert [frame_id(f) for f in r] == list(range(50))
    perm = np.random.default_rng(2).permutation(50)
    assert [frame_id(f) for f in r.read(perm)] == perm.tolist()
    win = VideoReader(path, fps=30, from_timestamp_s=17 / 30, to_timestamp_s=41 / 30)
    assert [frame_id(f) for f in win] == list(range(17, 41))
    assert [frame_id(f) for f in win.read([23, 0, 5])] == [40, 17, 22]
    # Windows starting around a keyframe, where a frame shown before the keyframe is decoded
    # after it was sent (its dts precedes the keyframe's).
    for a in range(20, 28):
        win = VideoReader(path, fps=30, from_timestamp_s=a / 30, to_timestamp_s=(a + 6) / 30)
        assert win.missing == ()
        assert [frame_id(f) for f in win] == list(range(a, a + 6))
        assert [frame_id(f) for f in win.read([1, 0])] == [a + 1, a]


@pytest.mark.parametrize("codec", CODECS)
def test_iteration_equals_random_reads(tmp_path: Path, codec: str) -> None:
    path = tmp_path / "v.mp4"
    encode_video(path, [smooth(i) for i in range(25)], fps=30, codec=codec, gop=6)
    r = VideoReader(path, fps=30)
    seq = np.stack(list(r))
    rand = r.read(np.random.default_rng(1).permutation(25))
    order = np.argsort(np.random.default_rng(1).permutation(25))
    np.testing.assert_array_equal(seq, rand[order])
    r.read([20, 3])  # leave the decoder somewhere in the middle; iteration must restart
    np.testing.assert_array_equal(np.stack(list(r)), seq)


def test_iteration_does_not_seek_per_frame(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(30)], fps=30, codec="libsvtav1")
    r = VideoReader(path, fps=30)
    spy = spy_on(r, monkeypatch)
    assert [frame_id(f) for f in r] == list(range(30))
    assert spy.seeks == [0]


# --- v3.0 concatenated files -----------------------------------------------------------------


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


@pytest.mark.parametrize("codec", ["libsvtav1", "h264"])
def test_v30_window_of_second_episode(tmp_path: Path, codec: str) -> None:
    path = tmp_path / "file-000.mp4"
    fps = 30
    # crf 20: at the default 30 the SVT-AV1 of the PyAV 15 wheels codes one hard-edged block
    # of frame 110 as white (a coding error that plain PyAV decoding shows too)
    with VideoWriter(path, fps=fps, width=W, height=H, codec=codec, gop=4, crf=20) as w:
        assert w.next_timestamp_s == 0.0
        for i in range(13):  # episode 0: ids 0..12
            w.write(id_frame(i))
        from_b = w.next_timestamp_s
        for i in range(17):  # episode 1: ids 100..116
            w.write(id_frame(100 + i))
        to_b = w.next_timestamp_s
    assert from_b == pytest.approx(13 / fps)
    assert to_b == pytest.approx(30 / fps)
    a = VideoReader(path, fps=fps, from_timestamp_s=0.0, to_timestamp_s=from_b)
    assert len(a) == 13
    assert [frame_id(f) for f in a] == list(range(13))
    b = VideoReader(path, fps=fps, from_timestamp_s=from_b, to_timestamp_s=to_b)
    assert len(b) == 17
    assert b.missing == ()
    assert [frame_id(f) for f in b] == [100 + i for i in range(17)]
    assert [frame_id(f) for f in b.read([16, 0, 5])] == [116, 100, 105]
    np.testing.assert_allclose(b.timestamps_s, from_b + np.arange(17) / fps, atol=1e-6)
    # Without to_timestamp_s the window runs to the end of the file.
    assert len(VideoReader(path, fps=fps, from_timestamp_s=from_b)) == 17
    # float32 timestamps as stored in parquet still land inside the half-period tolerance
    c = VideoReader(path, fps=fps, from_timestamp_s=float(np.float32(from_b)), to_timestamp_s=to_b)
    assert [frame_id(f) for f in c.read([0, 16])] == [100, 116]


def test_window_beyond_end_reports_missing_frames(tmp_path: Path) -> None:
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(10)], fps=30, codec="mpeg4")
    r = VideoReader(path, fps=30, from_timestamp_s=5 / 30, to_timestamp_s=12 / 30)
    assert len(r) == 7
    assert r.n_found == 5
    assert r.missing == (5, 6)
    assert [frame_id(f) for f in r.read([4, 0])] == [9, 5]
    with pytest.raises(VideoError, match=r"episode frame 5 .*expects 7 frames .* has 5"):
        r.read([5])
    got: list[int] = []
    with pytest.raises(VideoError, match=r"v.mp4: episode frame 5.*expects 7.*has 5.*5-6"):
        for f in r:
            got.append(frame_id(f))
    assert got == [5, 6, 7, 8, 9]


def test_window_without_frames_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(10)], fps=30, codec="mpeg4")
    with pytest.raises(VideoError, match=r"no frame in the window \[1\.0000 s, 2\.0000 s\)"):
        VideoReader(path, fps=30, from_timestamp_s=1.0, to_timestamp_s=2.0)


# --- gaps, rates and tolerance ---------------------------------------------------------------


def test_hole_in_stream_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "hole.mp4"
    write_raw(path, [0, 1, 2, 3, 4, 6, 7, 8, 9])  # frame 5 never recorded
    r = VideoReader(path, fps=30)
    assert len(r) == 10
    assert r.n_found == 9
    assert r.missing == (5,)
    assert np.isnan(r.timestamps_s[5])
    assert [frame_id(f) for f in r.read([6, 4])] == [5, 4]  # id_frame(k) is the k-th written
    with pytest.raises(VideoError, match=r"hole.mp4: episode frame 5 .*expects 10 frames.*has 9"):
        r.read([1, 5])
    got: list[int] = []
    with pytest.raises(VideoError, match="episode frame 5"):
        got.extend(frame_id(f) for f in r)
    assert got == [0, 1, 2, 3, 4]
    check = check_frame_count(r, 10, episode_index=3, key="observation.images.endoscope.left")
    assert not check.ok
    assert check.flag == "frames_mismatch:observation.images.endoscope.left"
    assert "episode 3, observation.images.endoscope.left" in check.message
    assert "has 9 frames but the parquet has 10 rows (1 frame fewer)" in check.message
    assert "missing episode frames 5" in check.message


def test_wrong_fps_is_caught(tmp_path: Path) -> None:
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(20)], fps=30, codec="mpeg4")
    with pytest.raises(VideoError, match=r"v.mp4: .*fps=15.*its stream says 30 fps"):
        VideoReader(path, fps=15)
    r = VideoReader(path, fps=60)  # a 30 fps file read as 60 fps: every other frame missing
    assert r.missing == tuple(range(1, 39, 2))


def test_tolerance_boundary(tmp_path: Path) -> None:
    tick = Fraction(1, 15360)  # the mp4 time scale for 30 fps; 512 ticks per frame
    ok = tmp_path / "ok.mp4"
    write_raw(ok, [512 * k + (1 if k == 4 else 0) for k in range(8)], tick=tick)  # 65 us off
    assert [frame_id(f) for f in VideoReader(ok, fps=30, tolerance_s=1e-4)] == list(range(8))
    late = tmp_path / "late.mp4"
    write_raw(late, [512 * k + (2 if k == 4 else 0) for k in range(8)], tick=tick)  # 130 us
    with pytest.raises(VideoError, match=r"t=0\.133464 s is \+0\.000130 s off the 1/fps grid"):
        VideoReader(late, fps=30, tolerance_s=1e-4)
    assert len(VideoReader(late, fps=30)) == 8  # default: half a frame period


def test_reader_argument_errors(tmp_path: Path) -> None:
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(10)], fps=30, codec="mpeg4")
    with pytest.raises(VideoError, match="fps must be a positive finite number"):
        VideoReader(path, fps=0)
    with pytest.raises(VideoError, match="from_timestamp_s must be >= 0"):
        VideoReader(path, fps=30, from_timestamp_s=-1)
    with pytest.raises(VideoError, match="must be greater than from_timestamp_s"):
        VideoReader(path, fps=30, from_timestamp_s=0.2, to_timestamp_s=0.1)
    with pytest.raises(VideoError, match="tolerance_s"):
        VideoReader(path, fps=30, tolerance_s=0.5)
    with pytest.raises(DatasetNotFoundError, match="missing.mp4 does not exist"):
        VideoReader(tmp_path / "missing.mp4", fps=30)


def test_out_of_range_index(tmp_path: Path) -> None:
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(10)], fps=30, codec="mpeg4")
    r = VideoReader(path, fps=30)
    with pytest.raises(
        VideoError, match=r"v.mp4: episode frame index 10 is out of range; valid.*0\.\.9"
    ):
        r.read([3, 10])
    with pytest.raises(VideoError, match=r"index -1 is out of range"):
        r.read([-1])
    with pytest.raises(VideoError, match="1-D sequence of integers"):
        r.read(np.array([1.0, 2.0]))


# --- writer errors and atomicity -------------------------------------------------------------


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


# --- truncated files and frame-count checks --------------------------------------------------


def test_truncated_file(tmp_path: Path) -> None:
    path = tmp_path / "v.mp4"
    encode_video(path, [smooth(i) for i in range(20)], fps=30, codec="h264")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # the mp4 index (moov) is at the end: it is lost
    with pytest.raises(VideoError, match=r"cannot open .*v.mp4.*truncated or not a video"):
        VideoReader(path, fps=30)
    check = check_frame_count(path, 20, fps=30, episode_index=0, key="cam")
    assert not check.ok
    assert check.flag == "unreadable_video:cam"
    assert "truncated" in check.message
    with pytest.raises(VideoError, match="episode 0, cam: video .* cannot be read"):
        check_frame_count(path, 20, fps=30, episode_index=0, key="cam", strict=True)


def test_truncated_after_index_reports_missing_tail(tmp_path: Path) -> None:
    # moov first ("faststart"): the index survives the cut, the frames after it do not.
    path = tmp_path / "cut.mp4"
    with av.open(str(path), "w", options={"movflags": "faststart"}) as c:
        s = c.add_stream("mpeg4", rate=30, options={"g": "2"})
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        for k in range(20):
            fr = av.VideoFrame.from_ndarray(id_frame(k), format="rgb24")
            fr.pts = k
            for pkt in s.encode(fr):
                c.mux(pkt)
        for pkt in s.encode(None):
            c.mux(pkt)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    assert probe_video(path).n_frames == 20  # the container still says 20
    r = VideoReader(path, fps=30)
    assert len(r) == 20
    assert 0 < r.n_found < 20
    assert r.missing == tuple(range(r.n_found, 20))
    with pytest.raises(VideoError, match=rf"cut.mp4: episode frame {r.n_found} .*expects 20 .*has"):
        list(r)
    check = check_frame_count(r, 20)
    assert not check.ok
    assert f"has {r.n_found} frames but the parquet has 20 rows" in check.message


def test_check_frame_count(tmp_path: Path) -> None:
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(12)], fps=30, codec="mpeg4")
    good = check_frame_count(path, 12, episode_index=4)
    assert good.ok
    assert good.flag is None
    assert good.message == "episode 4: 12 frames match 12 parquet rows"
    more = check_frame_count(VideoReader(path, fps=30), 10, episode_index=4)
    assert not more.ok
    assert (more.n_frames, more.expected_rows) == (12, 10)
    assert "has 12 frames but the parquet has 10 rows (2 frames more)" in more.message
    assert "not truncated" in more.message
    with pytest.raises(VideoError, match="2 frames more"):
        check_frame_count(path, 10, fps=30, strict=True)
    # v3.0 window: the window says 14 frames, the file holds 12 from there on.
    win = check_frame_count(path, 14, fps=30, from_timestamp_s=0.0, to_timestamp_s=14 / 30)
    assert (win.n_window, win.n_frames, win.missing) == (14, 12, (12, 13))
    assert "missing episode frames 12-13" in win.message


# --- lifecycle -------------------------------------------------------------------------------


def test_reader_pickles_and_reopens(tmp_path: Path) -> None:
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(10)], fps=30, codec="libsvtav1")
    r = VideoReader(path, fps=30)
    r.read([1])
    clone = pickle.loads(pickle.dumps(r))
    assert len(clone) == 10
    assert [frame_id(f) for f in clone.read([8, 3])] == [8, 3]
    r.close()
    assert [frame_id(f) for f in r.read([2])] == [2]  # reopens after close
    r.close()
    assert "len=10" in repr(r)


def _run_in_fork(work: Callable[[], object], timeout_s: int = 20) -> object:
    """Run ``work`` in a forked child and return what it returned (pickled through a pipe).

    The child restores the default SIGALRM action before arming the alarm, so a hang inside C
    code (where a Python-level handler installed by another test would never run) kills the
    child and fails the test instead of hanging the whole run.
    """
    import os
    import signal

    # openh_kin.io.video collects garbage in the parent before every fork (its at-fork hook), so
    # a decoder left behind by an earlier test is not freed in the child.
    rfd, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        code = 1
        try:
            os.close(rfd)
            signal.signal(signal.SIGALRM, signal.SIG_DFL)
            signal.alarm(timeout_s)
            os.write(wfd, pickle.dumps(work()))
            code = 0
        finally:
            os._exit(code)
    os.close(wfd)
    with os.fdopen(rfd, "rb") as fh:
        data = fh.read()
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0, f"forked child failed: status {status}"
    return pickle.loads(data)


def test_reader_survives_fork(tmp_path: Path) -> None:
    # A DataLoader worker forks with the parent's reader already decoding; the child must
    # neither hang nor touch the parent's decoder (PyAV's per-thread swscale context and the
    # decoder threads do not survive a fork).
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(20)], fps=30, codec="libsvtav1")
    r = VideoReader(path, fps=30)
    r.read([5])
    av.VideoFrame(W, H, "yuv420p").to_ndarray(format="rgb24")  # PyAV's thread-local sws

    def child() -> list[int]:
        return [frame_id(f) for f in r.read([9, 1])] + [frame_id(f) for f in r][:3]

    assert _run_in_fork(child) == [9, 1, 0, 1, 2]
    assert [frame_id(f) for f in r.read([6])] == [6]


def test_reader_never_used_in_forked_child_is_freed_safely(tmp_path: Path) -> None:
    # A reader the child never uses (here: one suspended mid-iteration) is garbage-collected
    # in the child; freeing the parent's decoder there would join frame threads that do not
    # exist (a hang with PyAV 15). The fork hook parks it instead.
    import gc

    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(20)], fps=30, codec="libsvtav1")
    idle = VideoReader(path, fps=30)
    it = iter(idle)
    assert [frame_id(next(it)), frame_id(next(it))] == [0, 1]
    used = VideoReader(path, fps=30)
    used.read([5])
    holder = [idle, it]
    # free earlier tests' garbage here, so that the child's collection finds only these readers
    # (decoders of other libraries, e.g. torchvision's in the lerobot venvs, have the same
    # problem and are not ours to park)
    gc.collect()

    def child() -> list[int]:
        holder.clear()
        gc.collect()
        return [frame_id(f) for f in used.read([9, 1])]

    del idle, it
    assert _run_in_fork(child) == [9, 1]
    assert [frame_id(f) for f in holder[1]][:2] == [2, 3]  # the parent's iteration goes on


@pytest.mark.slow
def test_memory_stays_flat_over_long_iteration(tmp_path: Path) -> None:
    path = tmp_path / "long.mp4"
    encode_video(path, (smooth(i, 180, 320) for i in range(1500)), fps=30, codec="libsvtav1")
    r = VideoReader(path, fps=30)

    def rss_mib() -> float:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * 4096 / 2**20

    for _ in zip(range(200), r, strict=False):
        pass
    start = rss_mib()
    n = sum(1 for _ in r) + sum(1 for _ in r)
    assert n == 3000
    # 3000 frames of 320x180 RGB would be 518 MiB if any were kept.
    assert rss_mib() - start < 40
