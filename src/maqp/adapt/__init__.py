"""maqp.adapt — patch shape adaptation: plain PQGD (``maqp.adapt.pqgd``) and GLMBS (``maqp.adapt.glmbs``).

Both are one small class with a config (``PQGD(model, PQGDConfig(...))(x_adv, mask)``,
``GLMBS(model, GLMBSConfig(...))(x, mask, patch)``) and a functional form (:func:`pqgd`, :func:`glmbs`).
"""

from maqp.adapt.glmbs import (
    GLMBS,
    GLMBSConfig,
    GLMBSResult,
    RhoMeter,
    adaptive_depth_bound,
    glmbs,
    modality_sensitivity,
    sensitivity_ratio,
)
from maqp.adapt.pqgd import PQGD, PQGDConfig, pqgd

__all__ = [
    "GLMBS",
    "GLMBSConfig",
    "GLMBSResult",
    "RhoMeter",
    "adaptive_depth_bound",
    "glmbs",
    "modality_sensitivity",
    "sensitivity_ratio",
    "PQGD",
    "PQGDConfig",
    "pqgd",
]
