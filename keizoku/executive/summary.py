"""The run's summary (``keizoku run --summary FILE.json``) and its scoring against ground truth.

Keys: ``success``, ``failure_reason``, ``per_task_durations`` (task node name -> s of sim time; a
task is a skill node or a recognise-and-approach subtree; a name used twice sums), ``total_time_s``
(from the first tree tick, once the controller stands, to the tree's end), ``stop_time_s`` (the
part of it during which no locomotion or manipulation skill was making progress: the DRC key
figure of ``thesis/ch2.md`` §3), ``max_joint_temperature_c`` (the world model's
``joint_temperature`` over the run, null if nothing writes it) and ``localization_error``
(``{"xy_m", "yaw_deg"}``, null without ground truth), plus the run's identity and speed.

``localization_error`` is *scoring*: it compares the robot's own estimate at the end - the world
model's ``pose`` if localization writes one, else the controller's odometry (its commanded base
pose) - with the simulator's true base pose. The estimate's frame (the map frame, which is the
gait frame at start) is tied to the world by the true soles at the start of the mission
(``keizoku.benchmarks.walking.GroundTruthScorer``). Nothing in the run ever sees these numbers.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from keizoku.skills.base import planar_pose, wrap_angle


@dataclass
class Summary:
    mission: str
    scene: str
    seed: int
    style: str
    success: bool
    failure_reason: str | None
    per_task_durations: dict[str, float]
    total_time_s: float
    stop_time_s: float
    max_joint_temperature_c: float | None
    localization_error: dict[str, float] | None
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    real_time_factor: float = 0.0
    realtime: bool = False
    tree_ticks: int = 0
    overruns: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def write(self, path: str | Path) -> None:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(self.as_dict(), indent=2) + "\n")

    def line(self) -> str:
        result = "SUCCESS" if self.success else f"FAILURE ({self.failure_reason})"
        temp = "n/a" if self.max_joint_temperature_c is None else f"{self.max_joint_temperature_c:.1f} C"
        loc = ("n/a" if self.localization_error is None else
               f"{100 * self.localization_error['xy_m']:.1f} cm, {self.localization_error['yaw_deg']:.1f} deg")
        return (f"{self.mission} (scene {self.scene}, seed {self.seed}, style {self.style}): {result} in "
                f"{self.total_time_s:.1f} s, stop time {self.stop_time_s:.1f} s; hottest joint {temp}; "
                f"localization error {loc}; {self.sim_time_s:.1f} s simulated in {self.wall_time_s:.1f} s "
                f"(real-time factor {self.real_time_factor:.2f})")


class LocalizationScorer:
    """Ground-truth scoring of the robot's pose estimate (scoring only; see the module docstring).

    Args:
        backend: a ``SimBackend`` (anything else: no score).
        controller: the ``WholeBodyController`` (its gait frame is tied to the world now).
    """

    def __init__(self, backend: Any, controller: Any):
        self.backend = backend
        self._scorer = None
        if hasattr(backend, "ground_truth") and hasattr(backend, "model"):
            from keizoku.benchmarks.walking import GroundTruthScorer

            self._scorer = GroundTruthScorer(backend, controller)

    def error(self, estimate: tuple[float, float, float] | None) -> dict[str, float] | None:
        if self._scorer is None or estimate is None:
            return None
        x, y, yaw = estimate
        p, yaw_w = self._scorer.to_world(x, y, 0.0, yaw)
        gt = self.backend.ground_truth()
        return {"xy_m": float(math.hypot(p[0] - gt.base_position[0], p[1] - gt.base_position[1])),
                "yaw_deg": float(abs(math.degrees(wrap_angle(yaw_w - gt.yaw))))}


def estimated_pose(world: Any, controller: Any) -> tuple[float, float, float] | None:
    """The robot's own pose estimate: the world model's ``pose``, else the controller odometry."""
    est = planar_pose(world.value("pose"))
    if est is not None:
        return est
    status = getattr(controller, "status", None)
    return planar_pose(status.target_base_pose) if status is not None else None
