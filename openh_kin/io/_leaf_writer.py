"""Deprecated: ``openh_kin.io._leaf_writer`` moved to public modules; import from those.

The names now live in openh_kin.io.leaf_writer (LeafWriter), openh_kin.io.leaf_videos
(VideoSpec, EncodedVideo), openh_kin.io.leaf_stats (ImageStats, image_sample_indices, ...) and
openh_kin.io.leaf_layout (jhu_state_names, ...). This shim re-exports them with a
:class:`DeprecationWarning` and will be removed in openh-kin 0.2.
"""

from __future__ import annotations

import warnings

warnings.warn(
    (
        "openh_kin.io._leaf_writer is deprecated and will be removed in openh-kin 0.2; import "
        "from openh_kin.io.leaf_writer (LeafWriter), openh_kin.io.leaf_videos (VideoSpec, "
        "EncodedVideo), openh_kin.io.leaf_stats (ImageStats, image_sample_indices, ...) and "
        "openh_kin.io.leaf_layout (jhu_state_names, ...)"
    ),
    DeprecationWarning,
    stacklevel=2,
)

from openh_kin.io.leaf_layout import (  # noqa: E402
    HAMLYN_LEFT,
    HAMLYN_RIGHT,
    JHU_CAMERAS,
    V21_DATA_PATH,
    V21_VIDEO_PATH,
    V30_DATA_PATH,
    V30_VIDEO_PATH,
    hamlyn_names,
    jhu_state_names,
)
from openh_kin.io.leaf_stats import (  # noqa: E402
    IMAGE_STATS_DOWNSAMPLE_FROM,
    IMAGE_STATS_MAX_SAMPLES,
    IMAGE_STATS_MIN_SAMPLES,
    IMAGE_STATS_POWER,
    IMAGE_STATS_TARGET_SIZE,
    QUANTILE_KEYS,
    QUANTILES,
    ImageStats,
    image_downsample_step,
    image_sample_indices,
)
from openh_kin.io.leaf_videos import (  # noqa: E402
    EncodedVideo,
    VideoSpec,
)
from openh_kin.io.leaf_writer import (  # noqa: E402
    LeafWriter,
)

__all__ = [
    "HAMLYN_LEFT",
    "HAMLYN_RIGHT",
    "IMAGE_STATS_DOWNSAMPLE_FROM",
    "IMAGE_STATS_MAX_SAMPLES",
    "IMAGE_STATS_MIN_SAMPLES",
    "IMAGE_STATS_POWER",
    "IMAGE_STATS_TARGET_SIZE",
    "JHU_CAMERAS",
    "QUANTILES",
    "QUANTILE_KEYS",
    "V21_DATA_PATH",
    "V21_VIDEO_PATH",
    "V30_DATA_PATH",
    "V30_VIDEO_PATH",
    "EncodedVideo",
    "ImageStats",
    "LeafWriter",
    "VideoSpec",
    "hamlyn_names",
    "image_downsample_step",
    "image_sample_indices",
    "jhu_state_names",
]
