"""Walk 0.6 m forward, then step 0.4 m to the left: a mission written in Python.

A Python tree is a file with ``build_tree(context)`` returning a py_trees behaviour; ``context`` is
a ``keizoku.executive.MissionContext`` (``context.skill(...)`` makes checked skill nodes,
``context.approach(...)`` recognise-and-approach subtrees in the run's style). Module globals
``SCENE``, ``MAX_SECONDS`` and ``DESCRIPTION`` (else the docstring's first line) describe it.
"""

import py_trees

from keizoku.executive.behaviours import FallGuard, Timeout

SCENE = "flat"
MAX_SECONDS = 60.0


def build_tree(context):
    forward = context.skill("walk", name="forward", goal=(0.6, 0.0, 0.0))
    aside = context.skill("walk", name="aside", goal=(0.6, 0.4, 0.0))
    aside = py_trees.decorators.Retry(
        name="aside_retry", num_failures=2,
        child=Timeout(name="aside_timeout", child=aside, duration=20.0, clock=context.clock))
    steps = py_trees.composites.Sequence(name="forward_then_aside", memory=True, children=[forward, aside])
    return FallGuard(name="step_aside", child=steps, context=context.skill_context)
