"""openh_kin.io.video.codecs: encoder choice and its fallbacks."""

from __future__ import annotations

import pytest

from openh_kin.errors import VideoError
from openh_kin.io.video import (
    codecs,
    resolve_encoder,
)


def test_resolve_encoder_names() -> None:
    assert resolve_encoder("libsvtav1") == "libsvtav1"
    assert resolve_encoder("av1") == "libsvtav1"
    assert resolve_encoder("h264") in ("libx264", "libopenh264")
    assert resolve_encoder("mpeg4") == "mpeg4"
    with pytest.raises(VideoError, match=r"unsupported video codec 'vp9'.*libsvtav1"):
        resolve_encoder("vp9")


def test_resolve_encoder_falls_back_and_reports(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(codecs, "_encoder_exists", lambda name: name == "libaom-av1")
    assert resolve_encoder("libsvtav1") == "libaom-av1"
    monkeypatch.setattr(codecs, "_encoder_exists", lambda name: name == "mpeg4")
    with pytest.raises(VideoError, match=r"no encoder for 'libsvtav1'.*libaom-av1.*\['mpeg4'\]"):
        resolve_encoder("libsvtav1")
