"""Video decode and encode with PyAV: frames of an episode by index; AV1, H.264 and MPEG-4.

This package is the only place openh-kin touches video files. It reads the mp4 files of Open-H
leaves (LeRobot v2.1 and v3.0) and writes the videos of synthetic leaves so that lerobot loads
them.

Conventions
-----------
- **Frames** are numpy arrays of shape ``(H, W, 3)``, dtype ``uint8``, channels RGB (PyAV's
  ``rgb24``); batches are ``(N, H, W, 3)``. The RGB <-> YUV conversion is swscale's default
  (BT.601, limited range, for streams that declare no colour space) both ways, the same as
  PyAV's ``to_ndarray(format="rgb24")``.
- **Time.** A frame's time is its presentation timestamp ``pts * stream.time_base`` in seconds,
  measured from the start of the mp4 (the container's ``start_time`` is not subtracted, as in
  lerobot). Frame ``i`` of an episode is at ``from_timestamp_s + i / fps``. A decoded frame with
  time ``t`` is episode frame ``i = round((t - from_timestamp_s) * fps)`` when
  ``|t - from_timestamp_s - i / fps| <= tolerance_s`` (default: half a frame period, so every
  frame of a constant-rate stream maps to exactly one index).
- **v2.1 vs v3.0.** LeRobot v2.1 stores one mp4 per episode and camera, time starting at 0: read
  it with ``from_timestamp_s=0`` and no ``to_timestamp_s``. v3.0 concatenates episodes in one
  mp4; ``meta/episodes`` gives each episode's ``[from_timestamp, to_timestamp)`` window, and the
  frame of parquet row ``r`` of the episode is at ``from_timestamp + timestamp[r]``.
- **Writing.** :class:`VideoWriter` writes constant-frame-rate video, ``yuv420p`` by default,
  with the codec time base ``1 / fps`` as an exact :class:`~fractions.Fraction` and frame ``i``
  at ``pts = i`` (first frame at 0), so frame ``i`` is at exactly ``i / fps`` seconds, which is
  what lerobot's ``tolerance_s = 1e-4`` check needs. The mp4 muxer rescales to its own time
  scale (a multiple of the rate's numerator, e.g. 1/15360 for 30 fps), which keeps the times
  exact.
- **Frame-count mismatches are reported, never hidden**: a reader's ``len`` is the number of
  frames its window should hold; frames absent from the stream are listed in
  :attr:`VideoReader.missing`; reading one raises :class:`~openh_kin.errors.VideoError`.
  :func:`check_frame_count` compares a video with the episode's parquet row count.

Defaults follow lerobot 0.3.3's encoder (``libsvtav1``, ``yuv420p``, ``g=2``, ``crf=30``) but
with the fastest SVT-AV1 preset, because the synthetic generator encodes ~10^5 frames.

Modules, one job each (every public name is re-exported here, so ``from openh_kin.io.video
import VideoReader`` is the import to use):

- :mod:`~openh_kin.io.video.codecs`: encoder choice (:func:`resolve_encoder`), container
  formats, exact frame rates and the argument checks;
- :mod:`~openh_kin.io.video.probe`: :func:`probe_video` (:class:`VideoInfo`) without decoding;
- :mod:`~openh_kin.io.video.writer`: :class:`VideoWriter`, :func:`encode_video`,
  :func:`concat_videos` (v3.0 files by stream copy);
- :mod:`~openh_kin.io.video.reader`: :class:`VideoReader` (frames by episode index);
- :mod:`~openh_kin.io.video.fork`: what keeps open decoders safe across ``fork``;
- :mod:`~openh_kin.io.video.frame_count`: :func:`check_frame_count` against parquet rows.

Bad arguments raise :class:`~openh_kin.errors.ArgumentError` (also a ``VideoError``, which they
raised before); file content that cannot be decoded raises :class:`~openh_kin.errors.VideoError`.
"""

from openh_kin.io.video.codecs import DEFAULT_CODEC, resolve_encoder
from openh_kin.io.video.frame_count import FrameCountCheck, check_frame_count
from openh_kin.io.video.probe import VideoInfo, probe_video
from openh_kin.io.video.reader import VideoReader
from openh_kin.io.video.writer import VideoWriter, concat_videos, encode_video

__all__ = [
    "DEFAULT_CODEC",
    "FrameCountCheck",
    "VideoInfo",
    "VideoReader",
    "VideoWriter",
    "check_frame_count",
    "concat_videos",
    "encode_video",
    "probe_video",
    "resolve_encoder",
]
