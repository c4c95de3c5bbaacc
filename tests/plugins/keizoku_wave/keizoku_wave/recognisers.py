"""A trivial recogniser for tests: a marker whose detection error shrinks as the robot nears it.

It "sees" a marker at ``TRUE_POSE`` (map frame) with an error proportional to the distance from
the robot's own odometry (the controller's commanded base pose, through the skill context): far
away the estimate is off by centimetres, up close it is nearly exact - the situation that makes
recognising while walking pay. Deterministic; no ground truth.
"""

from __future__ import annotations

import math

TRUE_POSE = (1.6, 0.1, 0.0)
ERROR_PER_M = (0.08, -0.06, 0.04)  # m, m, rad of error per metre of distance


def marker(context):
    T = context.controller.base_pose()
    d = math.hypot(TRUE_POSE[0] - T[0, 3], TRUE_POSE[1] - T[1, 3])
    return tuple(v + e * d for v, e in zip(TRUE_POSE, ERROR_PER_M))


def never(context):
    return None
