"""``keizoku run MISSION --resume DIR`` end to end (issue 6 with issue 4's checkpoints).

A short mission in the textured room with every sensor on writes checkpoints (world model +
estimator states: joint temperatures, localization, the accumulated map) into a directory; a fresh
runner resumes from it and must carry on from that state, not from a fresh start. Then the command
line: the newest checkpoint damaged -> the previous good one is used and said so in one line; all
damaged -> a one-line error.
"""

from __future__ import annotations

import shutil
import textwrap
from pathlib import Path

import numpy as np
import pytest

from keizoku.cli import main
from keizoku.executive import Runner
from keizoku.world_model import checkpoint as C

pytestmark = pytest.mark.slow


def _tree(d: Path, name: str, root: str, scene: str = "room") -> Path:
    p = d / f"{name}.yaml"
    p.write_text(f"schema: keizoku.mission/1\nname: {name}\nscene: {scene}\nroot:\n"
                 + textwrap.indent(textwrap.dedent(root).strip() + "\n", "  "))
    return p


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("resume")
    tree = _tree(d, "short_walk", """
        type: fall_guard
        name: guarded
        child: {type: skill, skill: walk, name: go, params: {goal: [0.8, 0.0, 0.0]}}
        """)
    ckpt = d / "ckpt"
    runner = Runner(tree, seed=0, checkpoint=ckpt, checkpoint_period=2.0)
    summary = runner.run()
    assert summary.success, summary.failure_reason
    return {"dir": d, "tree": tree, "ckpt": ckpt, "runner": runner,
            "temperature": np.array(runner.world.value("joint_temperature").temperature),
            "map": runner.world.value("map"), "pose": runner.world.value("pose"),
            "sources": dict(runner.world.value("pose_sources")),
            "truth": runner.backend.ground_truth().base_position.copy()}


def test_a_run_writes_checkpoints_periodically_and_at_the_end(first_run):
    files = sorted(first_run["ckpt"].glob("ckpt-*.kzk"))
    assert len(files) == C.DEFAULT_KEEP  # written every 2 s over ~10 s, pruned to the newest 3
    loaded = C.load_latest(first_run["ckpt"])
    assert loaded.report is None
    assert {"thermal", "localization", "map"} <= set(loaded.estimator_states)
    assert loaded.header["unpicklable_entries"] == []  # every entry is in it (pose_sources too)
    assert "pose_sources" in loaded.entries
    assert loaded.stamp == pytest.approx(first_run["runner"].now, abs=0.01)  # the final one, at the end
    assert loaded.entries["map"].value.cloud.n == first_run["map"].cloud.n


def test_resume_brings_back_temperatures_map_and_pose(first_run, tmp_path):
    T_ckpt, m_ckpt, pose_ckpt = first_run["temperature"], first_run["map"], first_run["pose"]
    runner = Runner(first_run["tree"], seed=0, resume=first_run["ckpt"], checkpoint=tmp_path / "again")
    try:
        # the world model as it was at the checkpoint, before anything ran
        np.testing.assert_array_equal(runner.world.value("joint_temperature").temperature, T_ckpt)
        assert runner.world.value("map").cloud.n == m_ckpt.cloud.n
        np.testing.assert_array_equal(runner.world.value("pose").mean, pose_ckpt.mean)
        ests = {e.name: e for e, _ in runner.estimators}
        assert ests["map"].latest.cloud.n == m_ckpt.cloud.n  # the map builder took its state back
        loc = ests["localization"]
        # the particle filter (odom) and the SLAM correction came back: together, the map pose
        sources = {k: np.round(v.mean[:3], 3).tolist() for k, v in first_run["sources"].items()}
        restored = loc.T_map_odom() @ np.array([*loc.pf.mean[:3], 1.0])
        np.testing.assert_allclose(restored[:2], pose_ckpt.mean[:2], atol=0.05, err_msg=f"at the checkpoint: {sources}, true base {np.round(first_run['truth'], 3).tolist()}")
        assert loc.slam_ok
        first = runner.backend.read()
        housing = np.asarray(first.motor_temperature)
        # the walk warmed the windings: a fresh start from the housing thermistors would be colder
        assert np.max(T_ckpt - housing) > 1.0
        runner.run_until(runner.now + 2.0)
        # temperatures carry on from the checkpoint (never lose hot-motor history) ...
        T_now = np.array(runner.world.value("joint_temperature").temperature)
        assert np.max(np.abs(T_now - T_ckpt)) < 0.5
        assert np.max(T_now - housing) > 1.0
        # ... the map keeps accumulating into the restored one (its old voxels are all still there) ...
        m_now = runner.world.value("map")
        assert m_now is not m_ckpt  # a new revolution was integrated
        assert m_now.cloud.n >= m_ckpt.cloud.n and m_now.scans > m_ckpt.scans
        # ... and localization starts from the checkpointed estimate, not from the gait's origin
        pose_now = runner.world.value("pose")
        assert pose_now is not pose_ckpt
        assert np.hypot(*(pose_now.mean[:2] - pose_ckpt.mean[:2])) < 0.05
        assert np.hypot(*pose_ckpt.mean[:2]) > 0.5  # it had walked: the two are told apart
        # the resumed run checkpoints too
        assert C.load_latest(tmp_path / "again").entries["joint_temperature"].value is not None
    finally:
        runner.close()


def _stand_tree(d: Path) -> Path:
    return _tree(d, "stand_briefly", "{type: skill, skill: stand, name: wait, params: {duration: 0.3}}",
                 scene="flat")


def test_cli_resume_skips_a_damaged_newest_checkpoint_and_says_so(first_run, tmp_path, capsys):
    d = tmp_path / "ckpt"
    shutil.copytree(first_run["ckpt"], d)
    files = sorted(d.glob("ckpt-*.kzk"))
    newest, good = files[-1], files[-2]
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 2])  # a crash mid-copy, a bad sector: cut short
    T_good = C.read_checkpoint(good)[1]["entries"]["joint_temperature"][0].temperature
    out = tmp_path / "after"
    rc = main(["run", str(_stand_tree(tmp_path)), "--resume", str(d), "--no-sensors", "--checkpoint", str(out)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    warn = [line for line in cap.err.splitlines() if newest.name in line]
    assert len(warn) == 1 and "truncated" in warn[0] and f"resumed from {good.name}" in warn[0], cap.err
    assert "Traceback" not in cap.err
    assert "SUCCESS" in cap.out.strip().splitlines()[-1]
    # the run carried on from the good checkpoint's temperatures (not the damaged one, not ambient)
    T_after = C.load_latest(out).entries["joint_temperature"].value.temperature
    assert np.max(np.abs(T_after - T_good)) < 0.5 and np.max(T_good) > 26.0


def test_cli_resume_with_every_checkpoint_damaged_is_one_line(first_run, tmp_path, capsys):
    d = tmp_path / "ckpt"
    shutil.copytree(first_run["ckpt"], d)
    for f in d.glob("ckpt-*.kzk"):
        raw = bytearray(f.read_bytes())
        raw[-10] ^= 0xFF  # one flipped byte in each payload: the checksum catches it
        f.write_bytes(bytes(raw))
    rc = main(["run", str(_stand_tree(tmp_path)), "--resume", str(d), "--no-sensors"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.count("\n") == 0 and "no good checkpoint in" in err and "Traceback" not in err
