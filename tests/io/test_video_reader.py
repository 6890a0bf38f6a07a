"""openh_kin.io.video.reader: frames by episode index, windows, seeks, missing frames."""

from __future__ import annotations

import pickle
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest
from video_helpers import CODECS, H, W, frame_id, id_frame, smooth, spy_on, write_raw

from openh_kin.errors import DatasetNotFoundError, VideoError
from openh_kin.io.video import (
    VideoReader,
    VideoWriter,
    check_frame_count,
    encode_video,
    probe_video,
)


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


def test_bad_arguments_are_argument_errors(tmp_path: Path) -> None:
    from openh_kin.errors import ArgumentError

    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(10)], fps=30, codec="mpeg4")
    for kwargs in ({"fps": 0}, {"fps": 30, "from_timestamp_s": -1}, {"fps": 30, "threads": 0}):
        with pytest.raises(ArgumentError) as info:
            VideoReader(path, **kwargs)
        assert isinstance(info.value, VideoError)
    r = VideoReader(path, fps=30)
    with pytest.raises(ArgumentError, match="index 10 is out of range"):
        r.read([10])
    with pytest.raises(ArgumentError, match="1-D sequence of integers"):
        r.read(np.array([0.5]))
    # content errors stay VideoError only
    with pytest.raises(VideoError) as info:
        VideoReader(path, fps=30, from_timestamp_s=5.0, to_timestamp_s=6.0)
    assert not isinstance(info.value, ArgumentError)
