"""The executive without the simulator: tree loading and its refusals, skill specs and discovery,
the resource arbiter, the generic behaviours on a fake world, the tree ticker, the clock, the CLI
listings and the benchmark's shape. (``test_executive_sim.py`` steps the real robot.)"""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

import numpy as np
import py_trees
import pytest

from keizoku.cli import main
from keizoku.executive import (
    FallGuard, Mission, OperatorStop, RecogniseWhileMoving, StopAndRecognise, StopRequest, ThermalGuard, Timeout,
    TreeError, TreeTicker, discover, load_mission)
from keizoku.executive.clock import MultiRateClock, Rate
from keizoku.executive.plugins import PATH_ENV
from keizoku.executive.telemetry import ControlSummary
from keizoku.skills.base import (
    Grant, Parameter, ParameterError, ResourceArbiter, SkillContext, joints_below, planar_pose)
from keizoku.world_model.store import WorldModel

S = py_trees.common.Status
PLUGIN_DIR = Path(__file__).parent / "plugins" / "keizoku_wave"


def write_tree(tmp_path: Path, body: str, name: str = "t.yaml") -> Path:
    p = tmp_path / name
    p.write_text("schema: keizoku.mission/1\nname: test\n" + textwrap.dedent(body))
    return p


def refusal(path: Path) -> str:
    with pytest.raises(TreeError) as exc:
        load_mission(path)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith(str(path)) or msg.startswith(path.name) or path.name in msg
    return msg


# --- loading and refusing trees ----------------------------------------------------------------

def test_shipped_missions_load():
    m = load_mission("walk_to_goal")
    assert m.kind == "yaml" and m.scene == "flat"
    assert "walk_forward" in json.dumps(m.document)


def test_unknown_skill_is_refused_listing_the_known_ones(tmp_path):
    p = write_tree(tmp_path, """
        root:
          type: sequence
          children:
            - {type: skill, skill: wlak, name: go, params: {goal: [1, 0, 0]}}
        """)
    msg = refusal(p)
    assert "node 'go'" in msg and "unknown skill 'wlak'" in msg
    known = msg.split("known: ")[1].split(", ")
    assert {"look_at", "stand", "walk"} <= set(known) and known == sorted(known)


@pytest.mark.parametrize("params, words", [
    ("{goal: forward}", ["parameter 'goal'", "pose2d"]),
    ("{goal: [1, 0]}", ["parameter 'goal'", "pose2d"]),
    ("{goal: [1, 0, 0], step_length: fast}", ["parameter 'step_length'", "float"]),
    ("{goal: [1, 0, 0], speed: 2}", ["unknown parameter 'speed'", "known: goal"]),
    ("{}", ["parameter 'goal'", "required"]),
])
def test_bad_parameters_are_refused_with_name_and_type(tmp_path, params, words):
    p = write_tree(tmp_path, f"""
        root:
          type: skill
          skill: walk
          name: go
          params: {params}
        """)
    msg = refusal(p)
    assert "node 'go'" in msg
    for w in words:
        assert w in msg


def test_parallel_branches_claiming_the_same_resource_are_refused(tmp_path):
    p = write_tree(tmp_path, """
        root:
          type: parallel
          name: both
          children:
            - {type: skill, skill: walk, name: walk_a, params: {goal: [1, 0, 0]}}
            - type: sequence
              name: other
              children:
                - {type: skill, skill: look_at, params: {target: [1, 0, 1]}}
                - {type: skill, skill: stand, name: hold_still}
        """)
    msg = refusal(p)
    assert "node 'both'" in msg and "'walk_a' and 'other'" in msg and "base, legs" in msg


def test_parallel_of_disjoint_resources_loads(tmp_path):
    p = write_tree(tmp_path, """
        root:
          type: parallel
          policy: selected
          selected: [go]
          children:
            - {type: skill, skill: walk, name: go, params: {goal: [1, 0, 0]}}
            - {type: skill, skill: look_at, params: {target: [1, 0, 1], hold: true}}
        """)
    load_mission(p)


def test_schema_errors_name_the_node(tmp_path):
    p = write_tree(tmp_path, """
        root:
          type: sequence
          children:
            - {type: parallel, name: par, policy: al, children: [{type: stop}]}
        """)
    msg = refusal(p)
    assert "node 'par'" in msg and "policy" in msg and "'al'" in msg
    p = write_tree(tmp_path, """
        root:
          type: sequence
          children:
            - {type: sequnce, children: []}
        """, "t2.yaml")
    msg = refusal(p)
    assert "unknown node type 'sequnce'" in msg and "root.children[0]" in msg
    p = write_tree(tmp_path, """
        root:
          type: parallel
          name: p
          policy: selected
          selected: [nobody]
          children: [{type: stop}]
        """, "t3.yaml")
    assert "selected child 'nobody'" in refusal(p)


def test_unimportable_recogniser_is_refused(tmp_path):
    p = write_tree(tmp_path, """
        root:
          type: approach
          name: reach
          target: valve
          recogniser: no_such_module:recognise
        """)
    msg = refusal(p)
    assert "node 'reach'" in msg and "recogniser 'no_such_module:recognise' cannot be imported" in msg


def test_unknown_mission_and_bad_yaml(tmp_path):
    with pytest.raises(ValueError, match="unknown mission 'nope'; known: .*walk_to_goal"):
        load_mission("nope")
    p = tmp_path / "bad.yaml"
    p.write_text("root: [unclosed\n")
    assert "not valid YAML" in refusal(p)


def test_python_tree_resource_conflict_is_refused(tmp_path):
    p = tmp_path / "py_tree.py"
    p.write_text(textwrap.dedent("""
        import py_trees
        def build_tree(context):
            return py_trees.composites.Parallel(
                name="both", policy=py_trees.common.ParallelPolicy.SuccessOnAll(),
                children=[context.skill("walk", name="a", goal=(1, 0, 0)), context.skill("stand", name="b")])
        """))
    m = load_mission(p)
    ctx = _fake_mission_context()
    with pytest.raises(TreeError, match=r"py_tree.py: node 'both': parallel branches 'a' and 'b' both claim base, legs"):
        m.build(ctx)


def _fake_mission_context():
    from keizoku.executive.loader import MissionContext
    from keizoku.executive.plugins import registry

    return MissionContext(skill_context=SkillContext(controller=None, world=WorldModel(), clock=FakeClock()),
                          skills=registry())


# --- skills: parameters, conditions, discovery ---------------------------------------------------

def test_parameter_validation():
    p = Parameter("goal", "pose2d")
    assert p.validate([1, 2, 0.5]) == (1.0, 2.0, 0.5)
    assert p.validate({"x": 1, "y": 2, "yaw": 0}) == (1.0, 2.0, 0.0)
    with pytest.raises(ParameterError, match="expects pose2d"):
        p.validate([1, 2, float("nan")])
    assert Parameter("n", "int", 2).validate(3) == 3
    with pytest.raises(ParameterError):
        Parameter("n", "int", 2).validate(True)
    with pytest.raises(ParameterError, match="one of left, right"):
        Parameter("side", "str", "left", choices=("left", "right")).validate("up")
    with pytest.raises(ValueError, match="unknown type"):
        Parameter("x", "vector")


def test_builtin_skills_register_through_entry_points():
    reg = discover(path="")
    for name in ("walk", "stand", "look_at"):
        assert reg.sources[name].startswith("entry point"), reg.sources[name]
    walk = reg["walk"]
    assert walk.velocity_model == "walk" and walk.resources == {"legs", "base"}
    assert [p.name for p in walk.parameters][:1] == ["goal"]
    assert reg["look_at"].resources == {"head"}


def test_local_plugin_path_adds_a_skill():
    reg = discover(path=str(PLUGIN_DIR))
    assert "wave" in reg and str(PLUGIN_DIR) in reg.sources["wave"]
    assert reg["wave"].resources == {"right_arm"}
    assert not reg.errors


def test_broken_plugin_is_reported_not_fatal(tmp_path):
    (tmp_path / "broken_skill.py").write_text("raise RuntimeError('boom')\n")
    (tmp_path / "bad_resource.py").write_text(textwrap.dedent("""
        from keizoku.skills.base import Skill
        class Bad(Skill):
            name = "bad"
            resources = frozenset({"tail"})
        """))
    reg = discover(path=str(tmp_path))
    assert "walk" in reg
    text = " ".join(reg.errors)
    assert "RuntimeError: boom" in text and "unknown resources ['tail']" in text


def test_joint_temperature_condition_and_pose_parsing():
    from keizoku.world_model.types import PoseEstimate, ThermalState

    world = WorldModel()
    names = ("left_knee", "right_knee", "neck_yaw")
    world.write("joint_temperature", ThermalState(1.0, names, [40.0, 97.0, 99.0], [100.0] * 3, [100.0] * 3), 1.0)
    ok, why = joints_below(95.0, "knee")(world.snapshot())
    assert not ok and "right_knee is at 97.0 C" in why
    assert joints_below(99.5)(world.snapshot())[0]
    pose = PoseEstimate(np.array([1.0, 2.0, 0.9, 0.0, 0.0, 0.5]), np.eye(6))
    assert planar_pose(pose) == pytest.approx((1.0, 2.0, 0.5))
    assert planar_pose(np.eye(4)) == (0.0, 0.0, 0.0)
    assert planar_pose("nope") is None


# --- the arbiter ---------------------------------------------------------------------------------

class Owner:
    def __init__(self, name):
        self.name = name


def test_arbiter_grants_waits_for_rest_and_reports_conflicts():
    arb = ResourceArbiter()
    walk, look, walk2 = Owner("walk"), Owner("look"), Owner("walk2")
    assert arb.acquire(walk, {"legs", "base"})[0] is Grant.GRANTED
    assert arb.acquire(look, {"head"})[0] is Grant.GRANTED
    grant, why = arb.acquire(walk2, {"legs"})
    assert grant is Grant.HELD and "legs held by walk" in why
    moving = [True]
    arb.release_when(walk, lambda: not moving[0])
    grant, why = arb.acquire(walk2, {"legs"})
    assert grant is Grant.SETTLING and "waiting for walk" in why
    arb.poll()
    assert arb.settling == (walk,)
    moving[0] = False
    arb.poll()
    assert arb.acquire(walk2, {"legs"})[0] is Grant.GRANTED
    assert arb.acquire(Owner("both_arms"), {"arms"})[0] is Grant.GRANTED
    assert arb.acquire(Owner("left"), {"left_arm"})[0] is Grant.HELD


# --- generic behaviours on a fake world ----------------------------------------------------------

class FakeClock:
    def __init__(self):
        self.now = 0.0


def fake_context():
    return SkillContext(controller=None, world=WorldModel(), clock=FakeClock())


def control(state, reason=None, t=0.0):
    return ControlSummary(t, state, reason, "both", False, 0, np.zeros(6), 1.0, np.eye(4))


def tick(ticker, ctx, n=1, dt=0.1):
    for _ in range(n):
        ticker.tick()
        ctx.clock.now += dt
    return ticker.root.status


def test_fall_guard_halts_the_child_with_the_reason():
    ctx = fake_context()
    ctx.world.write("control", control("standing"), 0.0)
    child = py_trees.behaviours.Running(name="work")
    t = TreeTicker(FallGuard(name="guard", child=child, context=ctx), ctx.clock)
    assert tick(t, ctx) is S.RUNNING
    ctx.world.write("control", control("fallen", "pelvis tilted 40 deg"), 0.1)
    assert tick(t, ctx) is S.FAILURE
    assert child.status is S.INVALID
    assert t.failure_reason() == "guard: robot fell: pelvis tilted 40 deg"
    assert t.last[child] is S.RUNNING  # its real last status, though the guard invalidated it


def test_thermal_guard_fails_on_predicted_temperature_and_slows():
    from keizoku.world_model.types import ThermalState

    def temps(T, t):
        return ThermalState(t, ("left_knee", "right_knee"), T, [100.0, 100.0], [100.0, 100.0])

    for policy in ("fail", "slow"):
        ctx = fake_context()
        g = ThermalGuard(name="thermal", child=py_trees.behaviours.Running(name="work"), context=ctx,
                         limit_c=95.0, horizon_s=60.0, policy=policy)
        t = TreeTicker(g, ctx.clock)
        status = None
        for k in range(40):
            T = 80.0 + 0.1 * k  # 1 C/s: 80 + 60 = 140 predicted once the rate is known
            ctx.world.write("joint_temperature", temps([T - 10, T], ctx.clock.now), ctx.clock.now)
            status = tick(t, ctx)
            if status is not S.RUNNING:
                break
        if policy == "fail":
            assert status is S.FAILURE and k < 5
            assert "right_knee" in t.failure_reason() and "predicted" in t.failure_reason()
        else:
            assert status is S.RUNNING and ctx.speed_scale == 0.5 and g.slowed
            for _ in range(20):  # cooling, predicted well below the limit: full speed again
                ctx.world.write("joint_temperature", temps([60.0, 60.0], ctx.clock.now), ctx.clock.now)
                tick(t, ctx)
            assert ctx.speed_scale == 1.0


def test_sim_time_timeout_and_operator_stop():
    ctx = fake_context()
    t = TreeTicker(Timeout(name="limit", child=py_trees.behaviours.Running(name="w"), duration=1.0,
                           clock=ctx.clock), ctx.clock)
    assert tick(t, ctx, 10) is S.RUNNING
    assert tick(t, ctx, 2) is S.FAILURE and "timed out after 1 s" in t.failure_reason()
    req = StopRequest()
    t = TreeTicker(OperatorStop(name="op", child=py_trees.behaviours.Running(name="w"), request=req), ctx.clock)
    assert tick(t, ctx) is S.RUNNING
    req.request("hand on the e-stop")
    assert tick(t, ctx) is S.FAILURE and t.failure_reason() == "op: operator stop: hand on the e-stop"


class FakeWalk(py_trees.behaviour.Behaviour):
    """Walks 0.03 m per tick toward its (dynamic) goal; succeeds on arrival."""

    is_task = True

    def __init__(self, name, goal, log):
        super().__init__(name=name)
        self.goal, self.x, self.log = goal, 0.0, log

    def update(self):
        g = self.goal()
        if g is None:
            return S.RUNNING
        self.log.append((self.x, g))
        if abs(g[0] - self.x) < 0.05:
            return S.SUCCESS
        self.x += math.copysign(min(0.03, abs(g[0] - self.x)), g[0] - self.x)
        return S.RUNNING


def test_recognise_while_moving_updates_the_goal_while_walking():
    ctx = fake_context()
    walks = []

    def locomotion(name, goal):
        w = FakeWalk(name, goal, [])
        walks.append(w)
        return w

    seen = iter([(2.0, 0, 0), (1.8, 0, 0), (1.6, 0, 0)] + [(1.5, 0, 0)] * 50)
    node = RecogniseWhileMoving(name="approach", context=ctx, locomotion=locomotion,
                                recogniser=lambda c: next(seen), latency=0.3)
    t = TreeTicker(node, ctx.clock)
    for _ in range(60):
        if tick(t, ctx) is not S.RUNNING:
            break
    assert node.status is S.SUCCESS
    goals = [g for _, g in walks[0].log]
    assert len({g for g in goals}) >= 3, "the stance goal changed while walking"
    assert node.board.stance_goal.value == pytest.approx((1.5 - 0.6, 0.0, 0.0))
    assert walks[0].x == pytest.approx(0.9, abs=0.05)


def test_stop_and_recognise_stops_before_moving():
    ctx = fake_context()

    class Handle:
        walking, fallen, fall_reason = False, False, None

        def stop(self):
            pass

        def at_rest(self):
            return True

    ctx.controller = Handle()
    seen = iter([None, (1.5, 0, 0), (1.5, 0, 0)])
    node = StopAndRecognise(name="approach", context=ctx, locomotion=lambda n, g: FakeWalk(n, g, []),
                            recogniser=lambda c: next(seen), latency=0.3)
    t = TreeTicker(node, ctx.clock)
    for _ in range(80):
        if tick(t, ctx) is not S.RUNNING:
            break
    assert node.status is S.SUCCESS
    assert node.board.misses == 1 and node.board.recognitions == 2


# --- ticker, clock, CLI listings, benchmark ------------------------------------------------------

def test_ticker_times_tasks_and_renders():
    ctx = fake_context()

    class Task(py_trees.behaviours.Running):
        is_task = True

    a = Task(name="a")
    root = py_trees.composites.Sequence(name="root", memory=True, children=[
        Timeout(name="t", child=a, duration=0.45, clock=ctx.clock), py_trees.behaviours.Success(name="after")])
    t = TreeTicker(py_trees.decorators.FailureIsSuccess(name="ok", child=root), ctx.clock)
    while tick(t, ctx) is S.RUNNING:
        pass
    assert t.durations["a"] == pytest.approx(0.5)
    assert "[*] a <Task> RUNNING (now INVALID)" in t.render()


def test_rates_fire_on_sim_time():
    r = Rate("x", 0.025)
    fired = [k for k in range(100) if r.due(k * 0.002)]
    assert len(fired) == 8 and fired[:3] == [0, 13, 25]


def test_multirate_clock_describes_rates():
    class IO:
        control_period, time = 0.002, 0.0

        def tick(self):
            self.time += 0.002

    clock = MultiRateClock(IO())
    clock.add("tree", 0.1)
    clock.add("pf", 0.025)
    assert clock.describe() == {"physics": 1000.0, "control": 500.0, "tree": 10.0, "pf": 40.0}


def test_cli_lists_trees_and_skills(capsys, monkeypatch):
    assert main(["trees"]) == 0
    out = capsys.readouterr().out
    assert "walk_to_goal" in out and "scene flat" in out
    monkeypatch.setenv(PATH_ENV, str(PLUGIN_DIR))
    assert main(["skills"]) == 0
    out = capsys.readouterr().out
    assert "walk [locomotion; resources base, legs, velocity model walk]" in out
    assert "goal: pose2d = required" in out and "step_length: float = 0.2" in out
    assert "wave [manipulation; resources right_arm]" in out and "cycles: int = 2" in out


def test_cli_refuses_a_bad_tree_in_one_line(tmp_path, capsys):
    p = write_tree(tmp_path, """
        root: {type: skill, skill: fly, name: up}
        """)
    assert main(["run", str(p)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "node 'up'" in err and "unknown skill 'fly'" in err


def test_cli_resume_without_checkpoints_is_one_line(capsys, tmp_path):
    import logging

    handlers = list(logging.getLogger().handlers)
    assert main(["run", "walk_to_goal", "--resume", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no checkpoint in" in err
    # a command that fails in set-up leaves no log handler behind on this test's (soon closed) stderr
    assert logging.getLogger().handlers == handlers


def test_bench_executive_shape():
    from keizoku.benchmarks.executive import bench_executive, make_tree

    assert sum(1 for _ in make_tree(100).iterate()) == 100
    out = bench_executive(sizes=(10, 100), rounds=1)
    assert set(out["by_size"]) == {"10", "100"} and out["overhead_ratio"] == max(out["by_size"].values())


def test_mission_from_function():
    m = Mission.from_function(lambda ctx: py_trees.behaviours.Success(name="s"), name="tiny")
    assert m.build(_fake_mission_context()).name == "s"


def test_yaml_approach_builds_in_either_style(tmp_path, monkeypatch):
    from keizoku.executive.common import Style
    from keizoku.executive.loader import MissionContext
    from keizoku.executive.plugins import registry

    monkeypatch.syspath_prepend(str(PLUGIN_DIR))
    p = write_tree(tmp_path, """
        root:
          type: approach
          name: reach
          target: marker
          recogniser: keizoku_wave.recognisers:marker
          planner: {standoff: 0.5}
          latency: 0.4
          params: {tolerance_xy: 0.03}
        """)
    m = load_mission(p)
    for style, cls in ((Style.DURING, RecogniseWhileMoving), (Style.STOP, StopAndRecognise)):
        ctx = MissionContext(skill_context=SkillContext(controller=None, world=WorldModel(), clock=FakeClock()),
                             skills=registry(), style=style)
        node = m.build(ctx)
        assert isinstance(node, cls) and node.name == "reach"
        walks = [n for n in node.iterate() if getattr(n, "skill", None) is not None]
        assert walks and all(w.params["tolerance_xy"] == 0.03 and callable(w.params["goal"]) for w in walks)
    p = write_tree(tmp_path, """
        root: {type: approach, name: reach, target: m, params: {goal: [1, 0, 0]}}
        """, "t2.yaml")
    assert "sets the goal itself" in refusal(p)


def test_progress_line_only_on_a_terminal():
    import io

    from keizoku.executive.progress import ProgressLine

    class Tty(io.StringIO):
        def isatty(self):
            return True

    class R:
        now, mission_time, stop_time_s = 3.0, 1.5, 0.2
        mission = Mission.from_function(lambda c: None, name="m")

        def current_tasks(self):
            return ["walk_forward", "look_ahead"]

    off = io.StringIO()
    ProgressLine(off).update(R())
    assert off.getvalue() == ""
    tty = Tty()
    line = ProgressLine(tty, interval=0.0)
    line.update(R())
    assert "walk_forward + look_ahead" in tty.getvalue() and "t =    1.5 s" in tty.getvalue()
    line.close()
    assert tty.getvalue().endswith("\r")


def test_skills_never_import_the_simulator():
    root = Path(__file__).resolve().parents[1] / "keizoku" / "skills"
    import ast

    for f in [*root.glob("*.py"), *(PLUGIN_DIR / "keizoku_wave").glob("*.py")]:
        tree = ast.parse(f.read_text())
        modules = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        modules += [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module]
        for m in modules:  # skills sit below the executive and never see the simulator
            assert not m.startswith(("keizoku.sim", "keizoku.executive", "mujoco")), (f, m)
        assert not any(isinstance(n, ast.Attribute) and n.attr == "ground_truth" for n in ast.walk(tree)), f
