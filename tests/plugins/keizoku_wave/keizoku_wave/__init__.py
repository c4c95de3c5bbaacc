"""A third-party skill plugin for keizoku (the test of "adding a skill needs no edit of keizoku").

``wave`` raises the right palm and lowers it again, ``cycles`` times, through the controller's
skill API only. Use it without installing anything::

    KEIZOKU_SKILL_PATH=tests/plugins/keizoku_wave keizoku run tests/plugins/keizoku_wave/trees/wave.yaml

or install this directory (``pip install tests/plugins/keizoku_wave``): its ``pyproject.toml``
registers the skill under the ``keizoku.skills`` entry-point group.
"""

from __future__ import annotations

import numpy as np

from keizoku.skills.base import Category, Parameter, Skill, SkillBehaviour, Status, controller_ready, upright


class WaveBehaviour(SkillBehaviour):
    def start(self):
        side = self.params["side"]
        T0 = self.controller.palm_pose(side, frame="base")
        T1 = T0.copy()
        T1[:3, 3] += np.array([0.10, 0.0, self.params["height"]])
        path, durations = [], []
        for _ in range(self.params["cycles"]):
            path += [T1, T0]
            durations += [self.params["period"] / 2] * 2
        self.controller.move_hand_path(side, path, durations, frame="base")
        self.feedback_message = f"waving {self.params['cycles']} times"

    def step(self):
        if self.controller.hand_done(self.params["side"]):
            return Status.SUCCESS
        return Status.RUNNING

    def halt(self):
        self.controller.release_hand_target(self.params["side"])

    def terminate(self, new_status):
        if new_status is Status.SUCCESS:
            self.controller.release_hand_target(self.params["side"])
        super().terminate(new_status)


class WaveSkill(Skill):
    """Wave a hand."""

    name = "wave"
    description = "raise a palm and lower it again, `cycles` times"
    category = Category.MANIPULATION
    resources = frozenset({"right_arm"})
    reads = ("control",)
    parameters = (
        Parameter("cycles", "int", 2, "up-and-down cycles"),
        Parameter("height", "float", 0.12, "how far the palm rises [m]"),
        Parameter("period", "float", 1.6, "seconds per cycle"),
        Parameter("side", "str", "right", "which hand", choices=("right",)),
    )
    preconditions = (controller_ready,)
    hold_conditions = (upright,)
    behaviour = WaveBehaviour
