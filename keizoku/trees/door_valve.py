"""Open the door, walk through it, then turn the valve on the far wall (past the table and over the step).

The thesis's DoorThenValve mission (ch. 6 §3.4): the stop-time comparison of recognition during
locomotion against stop-and-recognise runs on it. Building blocks: ``keizoku/trees/_drc.py``.
"""

import py_trees

from keizoku.executive.behaviours import FallGuard
from keizoku.trees import _drc

SCENE = "drc_indoor"
MAX_SECONDS = 600.0
TARGETS = ("door", "valve")
TARGET_REGIONS = _drc.TARGET_REGIONS  # where the cloud recognisers look
TASK_ORDER = [("open door", {}), ("turn valve", {})]


def build_tree(context):
    mission = py_trees.composites.Sequence(name="door_valve", memory=True, children=[
        _drc.door(context), _drc.valve(context)])
    return FallGuard(name="door_valve_guard", child=mission, context=context.skill_context)


def build_tasks(context):
    return _drc.tasks(context, with_box=False)
