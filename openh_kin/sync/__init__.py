"""Video-to-state synchronisation and tracking review (``openh-sync``).

The paper (Data and Evaluation, "Video-state synchronization"): one offset per main-endoscopy clip,
selected by cross-validated landmark prediction with regularised linear regression; the released
pairing is kept when no estimate is available (and for CAO and Hamlyn). After tracking review only
intervals with landmark coverage, visible motion and agreement with the recorded states are
retained. See ``docs/sync.md``.

* :func:`apply_offsets` pairs video frames with states under an offset (the one function the
  dataset and the CLI both use); offsets follow docs/conventions.md.
* :func:`estimate_offset` (one clip) and :func:`estimate_cohort` (the offsets file: the first
  pass per clip, then the pooled second pass of :mod:`openh_kin.sync.pooled`, each clip again
  with the map learned from the other clips of its group); :func:`review_episode` and
  :func:`review_cohort` (the retained-interval manifest).
* :func:`load_offsets` / :func:`load_retained` read the two files this stage writes.
"""

from __future__ import annotations

from openh_kin.sync.align import Aligned, apply_offsets, recording_clock, slerp
from openh_kin.sync.cohort import estimate_cohort, review_cohort
from openh_kin.sync.estimate import ClipEstimate, SyncParams, estimate_offset
from openh_kin.sync.records import (
    OFFSETS_SCHEMA,
    RETAINED_SCHEMA,
    STATUSES,
    DroppedRange,
    OffsetRecord,
    RetainedFile,
    load_offsets,
    load_retained,
    read_retained,
    write_offsets,
    write_retained,
)
from openh_kin.sync.review import ReviewParams, ReviewResult, review_episode

__all__ = [
    "OFFSETS_SCHEMA",
    "RETAINED_SCHEMA",
    "STATUSES",
    "Aligned",
    "ClipEstimate",
    "DroppedRange",
    "OffsetRecord",
    "RetainedFile",
    "ReviewParams",
    "ReviewResult",
    "SyncParams",
    "apply_offsets",
    "estimate_cohort",
    "estimate_offset",
    "load_offsets",
    "load_retained",
    "read_retained",
    "recording_clock",
    "review_cohort",
    "review_episode",
    "slerp",
    "write_offsets",
    "write_retained",
]
