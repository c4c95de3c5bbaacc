"""Walk over the step and turn the valve on the wall beyond it (scene step_valve).

The valve-stance experiment (thesis ch. 6 §3.2) runs on it: the stance error where the turn
begins, with fused localization against gait-generator odometry alone. Building blocks:
``keizoku/trees/_drc.py``.
"""

from keizoku.executive.behaviours import FallGuard
from keizoku.trees import _drc

SCENE = "step_valve"
MAX_SECONDS = 300.0
TARGETS = ("valve",)
VALVE_HINT = (4.7, 0.0, 1.1)
TARGET_REGIONS = {"valve": (VALVE_HINT[:2], 1.5)}  # where the valve recogniser looks
TASK_ORDER = [("turn valve", {})]


def _valve(context):
    return _drc.valve(context, hint=VALVE_HINT)


def build_tree(context):
    return FallGuard(name="step_valve_guard", child=_valve(context), context=context.skill_context)


def build_tasks(context):
    return {"turn valve": lambda: _valve(context), "go to": lambda target: _drc.go_to(context, target)}
