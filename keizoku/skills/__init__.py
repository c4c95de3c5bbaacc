"""Skills: the plugin interface (``keizoku.skills.base``) and the built-in skill plugins.

A skill is a :class:`~keizoku.skills.base.Skill` subclass registered under the entry-point group
``keizoku.skills``; the built-ins (``walk``, ``stand``, ``look_at`` in ``keizoku.skills.walk``)
are registered there by this project's own ``pyproject.toml``, exactly as a third-party package
registers its skills. The executive discovers them (``keizoku.executive.plugins``); skills never
import the executive or the simulator.
"""

from keizoku.skills.base import (
    PARAM_TYPES, PROGRESS_CATEGORIES, REQUIRED, RESOURCES, VELOCITY_MODELS, Category, Condition,
    ControllerHandle, Grant, Parameter, ParameterError, Phase, ResourceArbiter, Skill, SkillBehaviour,
    SkillContext, controller_ready, expand_resources, joints_below, planar_pose, upright)

__all__ = [
    "PARAM_TYPES", "PROGRESS_CATEGORIES", "REQUIRED", "RESOURCES", "VELOCITY_MODELS", "Category", "Condition",
    "ControllerHandle", "Grant", "Parameter", "ParameterError", "Phase", "ResourceArbiter", "Skill",
    "SkillBehaviour", "SkillContext", "controller_ready", "expand_resources", "joints_below", "planar_pose",
    "upright",
]
