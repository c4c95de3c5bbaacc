"""Checkpoints (keizoku.world_model.checkpoint): atomic, verified, falling back to the last good one.

Issue 4: "a truncated or corrupt checkpoint is detected (checksum), reported, and the previous good
one used: a crash loses at most one checkpoint interval and never hot-motor history".
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from keizoku.benchmarks.world import SyntheticWalk, synthetic_frame
from keizoku.robot.description import JOINT_NAMES
from keizoku.world_model import checkpoint as C
from keizoku.world_model.estimators import MapBuilder, ThermalEstimatorNode
from keizoku.world_model.mapping import MapParams
from keizoku.world_model.store import WorldModel
from keizoku.world_model.types import CarriedObject, PoseEstimate, Target


def _hot_run(n_frames: int = 300, seed: int = 0):
    """A world and its estimators after some high-torque ticks and a few mapped revolutions."""
    walk = SyntheticWalk(seed)
    world = WorldModel()
    thermal = ThermalEstimatorNode(init_from_thermistor=False)
    mapper = MapBuilder(MapParams(plane_period=math.inf))
    tau = np.full(len(JOINT_NAMES), 150.0)
    for k in range(n_frames):
        t, T, q, scan = walk.sample(k)
        frame = dataclasses.replace(synthetic_frame(t, q, scan), tau=tau)
        world.write("pose", PoseEstimate.from_matrix(T, source="pf", stamp=t), t)
        thermal.update(frame, None, world)
        mapper.update(frame, None, world)
    world.write("targets", {"valve": Target("valve", "valve", np.arange(6.0), np.eye(6), 7.0, 3)}, 7.0)
    world.write("carried_object", CarriedObject("box", (0.45, 0.32, 0.35), "left_palm"), 7.0)
    return world, [thermal, mapper]


def test_round_trip_restores_entries_temperatures_and_map(tmp_path):
    world, (thermal, mapper) = _hot_run()
    T_hot = thermal.estimator.T
    assert T_hot.max() > 25.5  # heated
    path = C.save_checkpoint(tmp_path, world, [thermal, mapper])
    assert path.name == "ckpt-00000001.kzk"

    world2 = WorldModel()
    thermal2, mapper2 = ThermalEstimatorNode(), MapBuilder(MapParams(plane_period=math.inf))
    loaded = C.resume(tmp_path, world2, [thermal2, mapper2])
    assert loaded.report is None and loaded.path == path
    assert np.array_equal(thermal2.estimator.T, T_hot)
    snap, snap2 = world.snapshot(), world2.snapshot()
    assert set(snap) == set(snap2) and world2.stamp == world.stamp
    for key in snap:
        assert snap2[key].version == snap[key].version and snap2[key].stamp == snap[key].stamp
    assert np.array_equal(snap2.value("joint_temperature").temperature, T_hot)
    assert np.array_equal(snap2.value("targets")["valve"].pose, np.arange(6.0))
    m, m2 = snap.value("map"), snap2.value("map")
    assert m2.cloud.n == m.cloud.n > 1000
    assert np.array_equal(m2.points(), m.points()) and np.array_equal(m2.counts(), m.counts())
    assert np.array_equal(m2.heightmap.observed, m.heightmap.observed, equal_nan=True)
    assert m2.points().flags.writeable is False
    # The builder resumes accumulating into the restored map (its stamp gate starts afresh).
    assert mapper2.latest is m2 or mapper2.latest.cloud.n == m.cloud.n
    assert len(mapper2.acc.voxels) == m.cloud.n
    # The thermal node resumes from the checkpoint, not from the thermistors of its first frame.
    walk = SyntheticWalk(0)
    t, T, q, scan = walk.sample(0)
    thermal2.update(synthetic_frame(t, q, scan), None, world2)
    assert np.allclose(thermal2.estimator.T, T_hot, atol=0.01)


def test_map_is_stored_once_although_world_and_builder_both_hold_it(tmp_path):
    world, ests = _hot_run(200)
    path = C.save_checkpoint(tmp_path, world, ests)
    header, obj = C.read_checkpoint(path)
    assert obj["estimators"]["map"]["map"] is obj["entries"]["map"][0]
    cloud_bytes = world.value("map").cloud.nbytes()
    assert header["payload_bytes"] < 1.6 * cloud_bytes + 4_000_000


def test_truncated_newest_falls_back_to_previous_good_with_a_one_line_report(tmp_path, caplog):
    world, ests = _hot_run(120)
    good = C.save_checkpoint(tmp_path, world, ests)
    ests[0].update(synthetic_frame(99.0, np.zeros(len(JOINT_NAMES)), SyntheticWalk(0).sample(0)[3]), None, world)
    newest = C.save_checkpoint(tmp_path, world, ests)
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 2])  # a crash mid-write of a non-atomic writer, or a bad disk
    with caplog.at_level(logging.WARNING, logger="keizoku.world_model.checkpoint"):
        loaded = C.load_latest(tmp_path)
    assert loaded.path == good
    assert loaded.report is not None and "\n" not in loaded.report
    assert newest.name in loaded.report and good.name in loaded.report and "truncated" in loaded.report
    assert any(loaded.report in r.getMessage() for r in caplog.records)


def test_corrupt_checksum_is_detected(tmp_path):
    world, ests = _hot_run(60)
    good = C.save_checkpoint(tmp_path, world, ests)
    bad = C.save_checkpoint(tmp_path, world, ests)
    data = bytearray(bad.read_bytes())
    data[-100] ^= 0xFF  # one flipped bit pattern in the payload, same length
    bad.write_bytes(bytes(data))
    with pytest.raises(C.CheckpointError, match="checksum"):
        C.read_checkpoint(bad)
    loaded = C.load_latest(tmp_path)
    assert loaded.path == good and "checksum" in loaded.report


def test_no_good_checkpoint_is_a_one_line_error(tmp_path):
    with pytest.raises(C.CheckpointError) as e:
        C.load_latest(tmp_path / "missing")
    assert "no checkpoint" in str(e.value) and "\n" not in str(e.value)
    world, ests = _hot_run(40)
    p = C.save_checkpoint(tmp_path, world, ests)
    p.write_bytes(b"KEIZOKU-CHECKPOINT 1\n{not json")
    with pytest.raises(C.CheckpointError) as e:
        C.load_latest(tmp_path)
    assert "no good checkpoint" in str(e.value) and "\n" not in str(e.value)


def test_numbered_files_keep_the_last_few_and_ignore_temporaries(tmp_path):
    world, ests = _hot_run(40)
    for _ in range(5):
        C.save_checkpoint(tmp_path, world, ests, keep=3)
    (tmp_path / ".ckpt-00000006.kzk.tmp-123").write_bytes(b"partial")  # a writer that died
    names = sorted(p.name for p in tmp_path.glob("ckpt-*.kzk"))
    assert names == ["ckpt-00000003.kzk", "ckpt-00000004.kzk", "ckpt-00000005.kzk"]
    assert C.load_latest(tmp_path).seq == 5
    cp = C.Checkpointer(tmp_path, period=2.0)
    assert cp.maybe_save(world, ests, 10.0) is not None
    assert cp.maybe_save(world, ests, 11.0) is None
    assert cp.maybe_save(world, ests, 12.5) is not None


def test_a_checkpoint_cannot_name_arbitrary_code(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("true",))

    payload = pickle.dumps({"entries": {"carried_object": (Evil(), 0.0, 1)}, "estimators": {}}, protocol=5)
    import hashlib

    header = {"seq": 1, "stamp": 0.0, "payload_bytes": len(payload),
              "sha256": hashlib.sha256(payload).hexdigest(), "codec": "pickle-5"}
    (tmp_path / "ckpt-00000001.kzk").write_bytes(C.MAGIC + json.dumps(header).encode() + b"\n" + payload)
    with pytest.raises(C.CheckpointError, match="not allowed"):
        C.load_latest(tmp_path)


def test_unpicklable_entry_is_left_out_not_the_whole_checkpoint(tmp_path):
    world, ests = _hot_run(40)
    import threading

    world.write("control", threading.Lock(), 1.0)  # something that does not pickle
    path = C.save_checkpoint(tmp_path, world, ests)
    header, _ = C.read_checkpoint(path)
    assert header["unpicklable_entries"] == ["control"]
    loaded = C.load_latest(tmp_path)
    assert "joint_temperature" in loaded.entries and "control" not in loaded.entries


CHILD = textwrap.dedent("""
    import dataclasses, math, sys
    import numpy as np
    from keizoku.benchmarks.world import SyntheticWalk, synthetic_frame
    from keizoku.robot.description import JOINT_NAMES
    from keizoku.world_model import checkpoint as C
    from keizoku.world_model.estimators import MapBuilder, ThermalEstimatorNode
    from keizoku.world_model.mapping import MapParams
    from keizoku.world_model.store import WorldModel
    from keizoku.world_model.types import PoseEstimate
    walk, world = SyntheticWalk(0), WorldModel()
    ests = [ThermalEstimatorNode(init_from_thermistor=False), MapBuilder(MapParams(plane_period=math.inf))]
    cp = C.Checkpointer(sys.argv[1], period=0.5)
    tau = np.full(len(JOINT_NAMES), 200.0)
    k = 0
    while True:
        t, T, q, scan = walk.sample(k)
        f = dataclasses.replace(synthetic_frame(t, q, scan), tau=tau)
        world.write("pose", PoseEstimate.from_matrix(T, stamp=t), t)
        for e in ests:
            e.update(f, None, world)
        p = cp.maybe_save(world, ests, t)
        if p is not None:
            m = world.value("map")
            print(p.name, repr(float(ests[0].estimator.T.max())), m.cloud.n if m else 0, flush=True)
        k += 1
""")


def test_crash_and_resume_restores_temperatures_and_map(tmp_path):
    """Kill a mapping, heating process with SIGKILL mid-run; a fresh one resumes where it was."""
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "MUJOCO_GL": "egl"})
    lines = []
    try:
        deadline = time.monotonic() + 60
        while len(lines) < 4 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line.split())
        assert len(lines) >= 4, proc.stderr.read() if proc.poll() is not None else "too slow"
    finally:
        proc.send_signal(signal.SIGKILL)  # no clean exit: whatever was mid-write stays broken
        proc.wait(timeout=10)
    world = WorldModel()
    thermal, mapper = ThermalEstimatorNode(), MapBuilder()
    loaded = C.resume(tmp_path, world, [thermal, mapper])
    reported = {name: (float(T), int(n)) for name, T, n in lines}
    assert loaded.path.name in reported or loaded.seq > int(lines[-1][0][5:13])
    T_max = float(thermal.estimator.T.max())
    assert T_max >= reported[lines[-1][0]][0] - 1e-9  # at least as hot as the last reported save
    assert T_max > 25.5
    assert world.value("map").cloud.n >= reported[lines[-1][0]][1] > 0
    assert np.array_equal(world.value("joint_temperature").temperature, thermal.estimator.T)
