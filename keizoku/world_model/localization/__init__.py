"""Localization (thesis ch. 4): velocity-error particle filter, visual odometry, virtual-scan 2-D SLAM.

Modules:

* ``motion_models``: per-mode velocity-error models (walk, drive, skate) with analytic propagation
  and sampled control updates (Eqs. 4.2-4.9, 4.15-4.16, 4.27-4.28, 4.30-4.40); pose helpers.
* ``fusion``: Gaussian fusion and the VO feedback (Eqs. 4.10-4.14, Sec. 4.3.3).
* ``particle_filter``: sampling, weighting, systematic resampling and refitting (Eqs. 4.17-4.29).
* ``visual_odometry``: keyframe PnP VO on colour + depth images (Sec. 4.3.1, Eq. 4.1).
* ``slam``: the virtual horizontal scan and a 2-D scan-to-map SLAM (Sec. 4.5).
* ``node``: ``LocalizationNode``, the world model's ``pose`` / ``pose_sources`` writer.

Nothing here imports MuJoCo or ``keizoku.sim``.
"""

from __future__ import annotations

from keizoku.world_model.types import PoseEstimate

from keizoku.world_model.localization.fusion import FeedbackState, feedback_step, fuse_gaussians  # noqa: E402
from keizoku.world_model.localization.motion_models import (  # noqa: E402
    SIM_GAIT, TABLE_4_1_GAIT, TABLE_4_1_VO, CarInput, CarModel, MotionModel, SkateInput, SkateModel,
    VelocityError, WalkInput, WalkModel, identify_velocity_error, model_for_mode)
from keizoku.world_model.localization.particle_filter import Observation, ParticleFilter, pf_update  # noqa: E402
from keizoku.world_model.localization.slam import ScanMatcher2D, virtual_scan, virtual_scan_angles  # noqa: E402
from keizoku.world_model.localization.visual_odometry import VisualOdometry, VOParams, VOResult  # noqa: E402
from keizoku.world_model.localization.node import LocalizationConfig, LocalizationNode  # noqa: E402

__all__ = [
    "PoseEstimate", "LocalizationNode", "LocalizationConfig",
    "MotionModel", "WalkModel", "CarModel", "SkateModel", "WalkInput", "CarInput", "SkateInput",
    "VelocityError", "TABLE_4_1_GAIT", "TABLE_4_1_VO", "SIM_GAIT", "identify_velocity_error", "model_for_mode",
    "fuse_gaussians", "FeedbackState", "feedback_step",
    "ParticleFilter", "Observation", "pf_update",
    "VisualOdometry", "VOParams", "VOResult",
    "virtual_scan", "virtual_scan_angles", "ScanMatcher2D",
]
