"""Deprecated: ``openh_kin.io._leaf_meta`` moved to public modules; import from those.

The names now live in openh_kin.io.leaf_meta (info.json), openh_kin.io.episode_table (the
episode table, tasks) and openh_kin.io.leaf_splits (parse_splits). This shim re-exports them
with a :class:`DeprecationWarning` and will be removed in openh-kin 0.2.
"""

from __future__ import annotations

import warnings

warnings.warn(
    (
        "openh_kin.io._leaf_meta is deprecated and will be removed in openh-kin 0.2; import from "
        "openh_kin.io.leaf_meta (info.json), openh_kin.io.episode_table (the episode table, "
        "tasks) and openh_kin.io.leaf_splits (parse_splits)"
    ),
    DeprecationWarning,
    stacklevel=2,
)

from openh_kin.io.episode_table import (  # noqa: E402
    EpisodeMeta,
    EpisodeTable,
    VideoRef,
    load_episode_table,
    load_tasks,
)
from openh_kin.io.leaf_meta import (  # noqa: E402
    DEFAULT_FEATURES,
    FeatureSpec,
    LeafInfo,
    flatten_names,
    format_template,
    read_info,
    template_regex,
)
from openh_kin.io.leaf_splits import (  # noqa: E402
    parse_splits,
)

__all__ = [
    "DEFAULT_FEATURES",
    "EpisodeMeta",
    "EpisodeTable",
    "FeatureSpec",
    "LeafInfo",
    "VideoRef",
    "flatten_names",
    "format_template",
    "load_episode_table",
    "load_tasks",
    "parse_splits",
    "read_info",
    "template_regex",
]
