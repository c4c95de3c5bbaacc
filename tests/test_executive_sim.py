"""The executive stepping the simulated robot (flat floor, no lidar/cameras: nothing here needs them).

Ground truth appears only in assertions (scoring); the runner, the skills and the trees never see it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import py_trees
import pytest

from keizoku.cli import main
from keizoku.executive import Mission, RecogniseWhileMoving, Runner, StopAndRecognise
from keizoku.executive.common import RunPhase
from keizoku.executive.plugins import PATH_ENV
from keizoku.sim.backend import SimBackend
from keizoku.world_model.estimator import Estimator
from keizoku.world_model.types import ThermalState

S = py_trees.common.Status
ROOT = Path(__file__).resolve().parents[1]
PLUGIN_DIR = ROOT / "tests" / "plugins" / "keizoku_wave"
SUMMARY_KEYS = {"success", "failure_reason", "per_task_durations", "total_time_s", "stop_time_s",
                "max_joint_temperature_c", "localization_error"}


def flat(seed: int = 0) -> SimBackend:
    return SimBackend("flat", seed, lidar=False, camera=False)


def yaml_tree(tmp_path: Path, root: str, name: str = "test") -> Path:
    p = tmp_path / f"{name}.yaml"
    p.write_text(f"schema: keizoku.mission/1\nname: {name}\nscene: flat\nroot:\n" + textwrap.indent(
        textwrap.dedent(root).strip() + "\n", "  "))
    return p


def walk_tree(tmp_path: Path, x: float) -> Path:
    return yaml_tree(tmp_path, f"""
        type: fall_guard
        name: guarded
        child: {{type: skill, skill: walk, name: go, params: {{goal: [{x}, 0.0, 0.0]}}}}
        """)


def stance_error(runner: Runner, goal) -> float:
    left, right = runner.context.controller.standing_feet()
    return float(np.hypot((left.x + right.x) / 2 - goal[0], (left.y + right.y) / 2 - goal[1]))


def test_walk_to_goal_mission_succeeds_on_flat():
    runner = Runner("walk_to_goal", backend=flat())
    start = runner.backend.ground_truth().base_position.copy()
    summary = runner.run()
    assert summary.success, summary.failure_reason
    assert set(summary.per_task_durations) == {"walk_forward", "look_ahead", "turn_back", "walk_back"}
    assert 8.0 < summary.per_task_durations["walk_forward"] < 20.0
    assert summary.stop_time_s < 1.0  # only the tree ticks between the walks
    assert summary.total_time_s == pytest.approx(sum(summary.per_task_durations[k] for k in
                                                     ("walk_forward", "turn_back", "walk_back")), abs=0.4)
    assert summary.localization_error is not None and summary.localization_error["xy_m"] < 0.15
    assert runner.world.value("control").state == "standing"
    gt = runner.backend.ground_truth()  # scoring: back near the start
    assert np.hypot(*(gt.base_position[:2] - start[:2])) < 0.2 and not runner.backend.fell()


def test_tick_by_tick_walk(tmp_path):
    runner = Runner(walk_tree(tmp_path, 0.4), backend=flat())
    runner.step()
    assert runner.phase is RunPhase.STARTING and runner.root.status is S.INVALID
    assert runner.world.value("control").state == "starting"
    js = runner.world.get("joint_state")
    assert js.value.q.shape == (33,) and js.stamp == pytest.approx(runner.now)
    assert runner.run_until(lambda r: r.phase is RunPhase.RUNNING, timeout=3.0)
    t0 = runner.t_start
    assert runner.root.status is S.RUNNING and runner.current_tasks() == ["go"]
    assert runner.run_until(lambda r: r.world.value("control").walking, timeout=0.5)
    assert runner.now - t0 <= 0.11  # the walk's first tree tick sent the footsteps
    # Tree ticks at 10 Hz of sim time: the walk behaviour is not re-ticked between them.
    n = runner.tree.count
    runner.run_until(runner.now + 0.098)
    assert runner.tree.count - n <= 1
    assert runner.run_until(lambda r: r.root.status is not S.RUNNING, timeout=15.0)
    assert runner.root.status is S.SUCCESS
    assert not runner.controller.gait.walking and stance_error(runner, (0.4, 0.0)) < 0.05
    runner.run()
    assert runner.done and runner.summary().success


class FakeThermal(Estimator):
    """Writes ``joint_temperature`` with one knee hot (or heating at ``rate`` C/s)."""

    name = "fake_thermal"
    period = 0.05

    def __init__(self, names, hot_c=97.0, rate=0.0):
        self.names, self.hot_c, self.rate, self.calls = tuple(names), hot_c, rate, 0
        self.knee = next(i for i, n in enumerate(self.names) if "knee" in n)

    def update(self, frame, control, world):
        self.calls += 1
        T = np.full(len(self.names), 35.0)
        T[self.knee] = self.hot_c + self.rate * frame.stamp
        n = len(self.names)
        world.write("joint_temperature", ThermalState(frame.stamp, self.names, T, np.full(n, 100.0),
                                                      np.full(n, 100.0)), frame.stamp)


def test_precondition_refuses_with_reason_and_nothing_moves(tmp_path):
    backend = flat()
    runner = Runner(walk_tree(tmp_path, 1.0), backend=backend, default_estimators=False)
    est = FakeThermal(backend.joint_names, hot_c=97.0)
    runner.add_estimator(est)
    summary = runner.run()
    assert not summary.success
    assert "go: precondition failed" in summary.failure_reason and "knee" in summary.failure_reason
    assert "97.0 C" in summary.failure_reason
    assert runner.controller.gait.landed == [] and runner.controller.gait.trajectory is None
    assert summary.max_joint_temperature_c == pytest.approx(97.0)
    assert est.calls == pytest.approx(runner.now / est.period, abs=2)  # at its period


def test_hold_condition_failure_stops_the_walk_at_rest_not_mid_swing():
    def far_enough(snapshot):
        x = snapshot.value("control").target_base_pose[0, 3]
        return x < 0.5, f"base at x = {x:.2f} m, past 0.5 m"

    mission = Mission.from_function(lambda ctx: ctx.skills["walk"].make_behaviour(
        name="go", context=ctx.skill_context, goal=(2.0, 0.0, 0.0), hold_conditions=[far_enough]), name="hold")
    runner = Runner(mission, backend=flat())
    assert runner.run_until(lambda r: r.root.status is S.FAILURE, timeout=20.0)
    t_fail = runner.now
    assert "hold-condition failed: base at x = 0.5" in runner.tree.failure_reason()
    assert runner.phase is RunPhase.SETTLING and runner.controller.gait.walking  # still finishing its step
    summary = runner.run()
    assert not summary.success and "hold-condition failed" in summary.failure_reason
    settle = runner.now - t_fail
    assert 0.2 < settle < 4.0  # several ticks, not one, not forever
    c = runner.world.value("control")
    assert c.state == "standing" and c.support == "both" and not c.walking
    left, right = runner.controller.gait.standing_feet()
    assert abs(left.x - right.x) < 0.02 and abs(left.y - right.y - 0.2) < 0.02  # feet side by side
    assert 0.5 < (left.x + right.x) / 2 < 1.1  # stopped soon after the condition, short of the goal
    assert not runner.backend.fell()


def test_operator_stop_preempts_and_the_robot_comes_to_rest(tmp_path):
    runner = Runner(walk_tree(tmp_path, 2.0), backend=flat())
    assert runner.run_until(lambda r: r.t_start is not None and r.now > r.t_start + 2.0, timeout=10.0)
    assert runner.controller.gait.walking
    runner.request_stop("operator said stop")
    summary = runner.run()
    assert not summary.success
    assert summary.failure_reason.endswith("operator stop: operator said stop")
    assert runner.world.value("control").state == "standing"
    assert len(runner.controller.gait.landed) < 10  # the 2 m walk (11 steps) did not finish
    assert not runner.backend.fell()


def _trace(seed: int, tmp_path: Path, until: float = 3.0) -> dict[str, np.ndarray]:
    runner = Runner(walk_tree(tmp_path, 0.4), backend=flat(seed))
    rows: dict[str, list] = {"t": [], "base": [], "q": [], "tau": [], "truth": []}

    def record(r):
        rows["t"].append(r.now)
        rows["base"].append(r.world.value("control").target_base_pose.copy())
        rows["q"].append(r.world.value("joint_state").q.copy())
        rows["tau"].append(r.world.value("joint_state").tau.copy())
        rows["truth"].append(r.backend.ground_truth().base_position.copy())  # scoring side only

    runner.on_tree_tick.append(record)
    runner.run_until(until)
    return {k: np.array(v) for k, v in rows.items()}


def test_stepped_runs_are_deterministic_per_seed(tmp_path):
    a, b = _trace(3, tmp_path), _trace(3, tmp_path)
    assert len(a["t"]) > 10 and not np.array_equal(a["base"][0], a["base"][-1])  # it walked
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    c = _trace(4, tmp_path, until=1.8)
    assert not np.array_equal(a["q"][:len(c["q"])], c["q"])  # the seed matters (sensor noise)


def _approach(style: str):
    sys.path.insert(0, str(PLUGIN_DIR))
    from keizoku_wave.recognisers import marker

    nodes = []

    def build(ctx):
        node = ctx.approach(name="reach_marker", target="marker", recogniser=marker, latency=0.5,
                            initial_goal=(0.8, 0.0, 0.0))
        nodes.append(node)
        return node

    runner = Runner(Mission.from_function(build, name="approach_marker"), style=style, backend=flat())
    return runner, runner.run(), nodes[0]


def test_recognise_while_moving_beats_stop_and_recognise_on_stop_time():
    during_runner, during, node = _approach("during")
    assert isinstance(node, RecogniseWhileMoving)
    assert during.success, during.failure_reason
    walking = [t for t, _ in node.board.stance_goal.history]
    assert len(walking) >= 3, "the stance goal was updated while walking"
    final = node.board.stance_goal.value
    assert stance_error(during_runner, final) < 0.05
    from keizoku_wave.recognisers import TRUE_POSE
    first = node.board.stance_goal.history[0][1]  # the first recognition (not the coarse initial goal)
    err = [abs(g[0] - (TRUE_POSE[0] - 0.6)) for g in (first, final)]
    assert err[1] < 0.5 * err[0]  # converged as the marker came close

    stop_runner, stop, snode = _approach("stop")
    assert isinstance(snode, StopAndRecognise)
    assert stop.success, stop.failure_reason
    assert snode.board.recognitions == 2
    assert during.stop_time_s < 0.5 * stop.stop_time_s, (during.stop_time_s, stop.stop_time_s)
    assert "reach_marker" in during.per_task_durations and "reach_marker" in stop.per_task_durations


def test_plugin_skill_runs_from_the_command_line_without_editing_keizoku(tmp_path):
    out = tmp_path / "summary.json"
    env = {**os.environ, PATH_ENV: str(PLUGIN_DIR), "MUJOCO_GL": "egl"}
    proc = subprocess.run([sys.executable, "-m", "keizoku.cli", "run", str(PLUGIN_DIR / "trees" / "wave.yaml"),
                           "--no-sensors", "--summary", str(out)], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    summary = json.loads(out.read_text())
    assert summary["success"] and summary["per_task_durations"]["wave"] > 1.0
    assert proc.stdout.strip().splitlines()[-1].startswith("wave_hello (scene flat, seed 0, style during): SUCCESS")


def test_cli_run_writes_summary_and_recording(tmp_path, capsys):
    tree = yaml_tree(tmp_path, """
        type: sequence
        name: short
        children:
          - {type: skill, skill: stand, name: wait, params: {duration: 0.3}}
          - {type: skill, skill: look_at, name: glance, params: {target: [1.0, 0.5, 1.0], duration: 0.3}}
        """)
    out, rrd = tmp_path / "s.json", tmp_path / "run.rrd"
    assert main(["run", str(tree), "--no-sensors", "--summary", str(out), "--record", str(rrd)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and "SUCCESS" in lines[0] and str(rrd) in lines[0]  # no progress line off a TTY
    summary = json.loads(out.read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["per_task_durations"] == pytest.approx({"wait": 0.3, "glance": 0.3}, abs=0.11)
    assert summary["stop_time_s"] == pytest.approx(summary["total_time_s"], abs=0.01)  # nothing moved on
    assert 20.0 < summary["max_joint_temperature_c"] < 60.0  # the default thermal estimator ran
    assert set(summary["localization_error"]) == {"xy_m", "yaw_deg"}
    assert rrd.stat().st_size > 10_000


def test_realtime_mode_paces_to_the_wall_clock(tmp_path):
    tree = yaml_tree(tmp_path, "{type: skill, skill: stand, name: wait, params: {duration: 0.5}}")
    runner = Runner(tree, backend=flat(), realtime=True)
    summary = runner.run()
    assert summary.success and summary.realtime
    assert summary.wall_time_s >= 0.95 * (summary.sim_time_s - 0.05)
    assert summary.real_time_factor < 1.05


def test_the_runner_hands_the_thermal_torque_limits_to_the_controller(tmp_path):
    runner = Runner(walk_tree(tmp_path, 0.2), backend=flat())
    runner.run_until(lambda r: r.tree.count >= 3, timeout=10.0)
    th = runner.world.value("joint_temperature")
    assert th is not None and runner.controller.torque_limits is not None
    knee = list(th.names).index("right_knee")
    from keizoku.robot.description import JOINT_NAMES

    assert runner.controller.torque_limits[JOINT_NAMES.index("right_knee")] == pytest.approx(th.torque_limit[knee])
    off = Runner(walk_tree(tmp_path, 0.2), backend=flat(), thermal_limiter=False)
    off.run_until(lambda r: r.tree.count >= 3, timeout=10.0)
    assert off.controller.torque_limits is None


def test_a_gaze_frees_the_neck_and_keeps_the_torso_lean(tmp_path):
    """While the head gazes, the neck leaves the rest posture (held there, it pitched 15 of its
    39 deg toward a box on a table); starting or ending the gaze keeps a lean the torso holds (the
    torso's posture task is rebuilt then: it once dropped pick_up's lean on its retry)."""
    tree = yaml_tree(tmp_path, "{type: skill, skill: stand, name: wait, params: {duration: 6.0}}")
    runner = Runner(tree, backend=flat())
    runner.run_until(1.5)
    wbc = runner.controller
    wbc.lean(0.2)
    wbc.look_at(np.array([0.45, 0.0, 0.75]))  # a box top half a metre ahead, gait frame
    assert wbc.posture_task.get_joint("waist_pitch") == pytest.approx(0.2)
    runner.run_until(3.5)
    neck = float(runner.backend.data.joint("neck_pitch").qpos[0])
    assert neck > np.radians(30.0), np.degrees(neck)
    wbc.look_at(None)
    assert wbc.posture_task.get_joint("waist_pitch") == pytest.approx(0.2)
    runner.run_until(5.5)
    assert float(runner.backend.data.joint("neck_pitch").qpos[0]) < neck - np.radians(15.0)
