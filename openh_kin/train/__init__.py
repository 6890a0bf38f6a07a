"""Training stages of the reference reconstruction network (torch).

* :mod:`openh_kin.train.stage1`: the visual feature network fitted on recorded states (the
  paper's protocol: duration selected on validation, refit on training + validation), then
  frozen; writes the visual store (``x^app``, ``q^v``, ``a^v``).
* :mod:`openh_kin.train.objectives`: the losses of stages 2-4 (paper, "Training objectives")
  on a batch and a model output.
* :mod:`openh_kin.train.staged`: stages 1-4 with duration selection on validation and refit on
  training + validation, calibration, checkpoints, resume, DDP, and ``predict_run`` that
  writes the predictions file (``openh-kin train`` / ``predict``; docs/training.md).

Submodules are imported on their own (``from openh_kin.train.stage1 import train_stage1``);
importing this package imports none of them.
"""

from __future__ import annotations
