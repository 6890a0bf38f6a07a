"""Reference models that consume Open-H kinematics (torch).

* :mod:`openh_kin.models.mstcn`: the paper's MS-TCN motion segmenter (model, loss, training,
  save and load).
* :mod:`openh_kin.models.reference`: the paper's reconstruction network (encoder, heads,
  refinement TCNs, displacement branch, differentiable WLS).
* :mod:`openh_kin.models.losses`: the paper's training losses (pointwise and motion).
* :mod:`openh_kin.models.baselines`: the paper's baselines on the same inputs.
* :mod:`openh_kin.models.registry`: every trainable model by name (proposed, ablations,
  baselines): ``build_model(name, stats)``.

Submodules are imported on their own (``from openh_kin.models.mstcn import train_segmenter``);
importing this package imports none of them, so it stays cheap.
"""

from __future__ import annotations
