"""Training stages of the reference reconstruction network (torch).

* :mod:`openh_kin.train.stage1`: the visual feature network fitted on recorded states (the
  paper's protocol: duration selected on validation, refit on training + validation), then
  frozen; writes the visual store (``x^app``, ``q^v``, ``a^v``).

Submodules are imported on their own (``from openh_kin.train.stage1 import train_stage1``);
importing this package imports none of them.
"""

from __future__ import annotations
