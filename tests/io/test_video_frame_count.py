"""openh_kin.io.video.frame_count: video frames against parquet rows, reported not hidden."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from video_helpers import id_frame

from openh_kin.errors import VideoError
from openh_kin.io.video import (
    VideoReader,
    check_frame_count,
    encode_video,
)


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


def test_negative_row_count_is_an_argument_error(tmp_path: Path) -> None:
    from openh_kin.errors import ArgumentError

    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(4)], fps=30, codec="mpeg4")
    for bad in (-1, 2.5, True):
        with pytest.raises(ArgumentError, match="expected_rows must be an integer >= 0"):
            check_frame_count(path, bad, fps=30)  # type: ignore[arg-type]
    assert check_frame_count(path, np.int64(4), fps=30).ok
