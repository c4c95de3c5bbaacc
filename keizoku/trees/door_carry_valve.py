"""Open the door while mapping the room, carry the box over the step to the second table, turn the valve.

The main mission of the DRC indoor scene (issue 7; thesis ch. 6 Fig. 6.8): approach the door
recognising it on the accumulated cloud, open it and walk through; approach the table recognising
the box by its checkerboard, pick it up; carry it over the step planning on the remembered map (the
box hides the feet from the lidar), put it on the second table; approach the valve recognising it
while walking, turn it one full turn. Building blocks: ``keizoku/trees/_drc.py``.
"""

import py_trees

from keizoku.executive.behaviours import FallGuard
from keizoku.trees import _drc

SCENE = "drc_indoor"
MAX_SECONDS = 900.0
TARGETS = ("door", "box", "valve")  # the recognisers this mission needs
TARGET_REGIONS = _drc.TARGET_REGIONS  # where the cloud recognisers look
TASK_ORDER = [("open door", {}), ("carry", {"object": "box", "place": "place_table"}), ("turn valve", {})]


def build_tree(context):
    mission = py_trees.composites.Sequence(name="door_carry_valve", memory=True, children=[
        _drc.door(context), _drc.carry(context), _drc.valve(context)])
    return FallGuard(name="door_carry_valve_guard", child=mission, context=context.skill_context)


def build_tasks(context):
    return _drc.tasks(context, with_box=True)
