"""Reconstruction networks (paper, Sec. Method, "Learned articulated motion constraints").

Submodules are imported on demand so that ``import openh_kin.models`` stays light:
``openh_kin.models.reference`` (the proposed network), ``openh_kin.models.losses`` (the
training objectives).
"""
