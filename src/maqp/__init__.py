"""maqp: Multimodal Adversarial Quality Policy for safe RGBD grasp detection.

Pipeline (one sub-package per stage):
    data -> models -> patch (HDPOS) -> adapt (GLMBS) -> safety (pipeline) -> experiments -> cli
"""

__version__ = "0.5.0"
