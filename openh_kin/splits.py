"""The splits file: grouped cross-validation folds of a cohort, written, read and checked.

The folds themselves are made by the splitters of :mod:`openh_kin.splitters` (the paper's
assignment, re-exported here); this module turns a cohort's episode table
(:mod:`openh_kin.inventory`) into a :class:`Splits` object and its file.

A splits file (:meth:`Splits.save`, schema :data:`SPLITS`, ``openh_kin.splits`` version 2)
records, per episode key, its group, stratum, frames, test fold and the folds it validates,
with the cohort definition, the parameters, input hashes and a checksum (sha256 of the
canonical JSON of everything else) that :func:`load_splits` verifies. Version 1 files (id
``openh-kin.splits``, made before the reader's rows decided the frame counts) are read
unchanged. :func:`check_splits` takes each leaf's inventory again, with the same function that
made the file, so an episode that became unreadable since is noticed.

A k-fold cohort with too few groups gets an empty validation set in some fold; that is an
error naming the counts unless ``allow_empty_val=True`` (``--allow-empty-val``), which makes
the splits with an :class:`EmptyValidationWarning` and records the choice in the file.

The module is the one to import from; the code lives in ``_splits_file`` (the object, its file
and :func:`load_splits`), ``_splits_make`` (:func:`make_splits`) and ``_splits_check``
(:func:`check_splits`).
"""

from __future__ import annotations

from openh_kin._splits_check import CheckReport, check_splits
from openh_kin._splits_file import (
    SPLITS,
    SPLITS_SCHEMA,
    SPLITS_SCHEMA_VERSION,
    EpisodeAssignment,
    Splits,
    SplitsFileModel,
    load_splits,
)
from openh_kin._splits_file import AssignmentModel as AssignmentModel
from openh_kin._splits_file import InputsModel as InputsModel
from openh_kin._splits_file import LeafRecordModel as LeafRecordModel
from openh_kin._splits_file import ManifestRecordModel as ManifestRecordModel
from openh_kin._splits_make import make_splits, make_splits_from_table
from openh_kin.cohorts import SPLIT_NAMES
from openh_kin.splitters import (
    EmptyValidationWarning,
    EvaluateOnly,
    FixedGroupPartition,
    FoldAssignment,
    GroupKFoldBalanced,
    SplitArgumentError,
    shuffle_keys,
)

__all__ = [
    "SPLITS",
    "SPLITS_SCHEMA",
    "SPLITS_SCHEMA_VERSION",
    "SPLIT_NAMES",
    "CheckReport",
    "EmptyValidationWarning",
    "EpisodeAssignment",
    "EvaluateOnly",
    "FixedGroupPartition",
    "FoldAssignment",
    "GroupKFoldBalanced",
    "SplitArgumentError",
    "Splits",
    "SplitsFileModel",
    "check_splits",
    "load_splits",
    "make_splits",
    "make_splits_from_table",
    "shuffle_keys",
]
