"""Video-to-state synchronisation and tracking review (``openh-sync``).

The paper (Data and Evaluation, "Video-state synchronization"): one offset per main-endoscopy clip,
selected by cross-validated landmark prediction with regularised linear regression; the released
pairing is kept when no estimate is available (and for CAO and Hamlyn). After tracking review only
intervals with landmark coverage, visible motion and agreement with the recorded states are
retained. See ``docs/sync.md``.

* :func:`apply_offsets` pairs video frames with states under an offset (the one function the
  dataset and the CLI both use); offsets follow docs/conventions.md.
* :func:`load_offsets` / :func:`load_retained` read the two files this stage writes.
"""

from __future__ import annotations

from openh_kin.sync.align import Aligned, apply_offsets, recording_clock, slerp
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

__all__ = [
    "OFFSETS_SCHEMA",
    "RETAINED_SCHEMA",
    "STATUSES",
    "Aligned",
    "DroppedRange",
    "OffsetRecord",
    "RetainedFile",
    "apply_offsets",
    "load_offsets",
    "load_retained",
    "read_retained",
    "recording_clock",
    "slerp",
    "write_offsets",
    "write_retained",
]
