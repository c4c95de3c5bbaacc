"""The world-model store, its value types, and the thermal estimator node (keizoku.world_model)."""

from __future__ import annotations

import dataclasses
import math
import threading

import numpy as np
import pytest

from keizoku.benchmarks.world import SyntheticWalk, synthetic_frame
from keizoku.robot.description import JOINT_NAMES
from keizoku.world_model.estimators import ThermalEstimatorNode
from keizoku.world_model.store import KEYS, UnknownKey, WorldModel
from keizoku.world_model.thermal import load_thermal_params
from keizoku.world_model.types import (
    CarriedObject, JointState, Plane, PoseEstimate, Target, ThermalState, matrix_to_pose6,
    pose6_to_matrix, rpy_to_matrix)


def test_writes_are_versioned_stamped_and_snapshots_immutable():
    w = WorldModel()
    assert w.write("locomotion_mode", "walk", 1.0) == 1
    snap = w.snapshot()
    assert w.write("locomotion_mode", "drive", 2.0) == 2
    assert snap.value("locomotion_mode") == "walk" and snap["locomotion_mode"].version == 1
    assert w.snapshot().value("locomotion_mode") == "drive" and w.stamp == 2.0
    assert w.snapshot() is w.snapshot()  # cached until the next write
    assert snap.age("locomotion_mode", 3.0) == 2.0 and math.isinf(snap.age("pose", 3.0))
    with pytest.raises(TypeError):
        snap._entries["pose"] = 1  # a read-only mapping
    with pytest.raises(UnknownKey) as e:
        w.write("pozе", 1, 0.0)
    assert "known:" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(UnknownKey):
        snap.value("nonsense")


def test_entry_values_are_frozen_with_read_only_arrays():
    q = np.zeros(3)
    js = JointState(0.0, ("a", "b", "c"), q, q, q)
    q[0] = 1.0  # the value owns a copy
    assert js.q[0] == 0.0
    for value in (js, PoseEstimate(np.zeros(6), np.eye(6)), Target("v", "valve", np.zeros(6), np.eye(6), 0.0),
                  CarriedObject("box", (0.4, 0.3, 0.3), "left_palm"),
                  ThermalState(0.0, ("a",), [30.0], [100.0], [100.0])):
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(value, dataclasses.fields(value)[0].name, None)
        arrays = [getattr(value, f.name) for f in dataclasses.fields(value)
                  if isinstance(getattr(value, f.name), np.ndarray)]
        assert arrays and all(not a.flags.writeable for a in arrays)
    with pytest.raises(ValueError):
        JointState(0.0, ("a",), np.zeros(2), np.zeros(1), np.zeros(1))


def test_pose_conventions_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        mean = np.r_[rng.normal(size=3), rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)]
        T = pose6_to_matrix(mean)
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
        assert np.allclose(pose6_to_matrix(matrix_to_pose6(T)), T)
    # URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll): a pure yaw turns x into y.
    assert np.allclose(rpy_to_matrix(0, 0, math.pi / 2) @ [1, 0, 0], [0, 1, 0])
    est = PoseEstimate.from_matrix(T, mode="walk", source="pf", stamp=3.0)
    assert np.allclose(est.matrix(), T) and est.mode == "walk" and est.stamp == 3.0


def test_plane_geometry():
    pl = Plane(normal=(0, 0, 2.0), offset=-0.3, inliers=10,
               polygon=[(0, 0, 0.15), (1, 0, 0.15), (1, 1, 0.15), (0, 1, 0.15)], centroid=(0.5, 0.5, 0.15))
    assert np.allclose(pl.normal, (0, 0, 1)) and pl.offset == pytest.approx(-0.15)
    assert pl.height_at(0.3, 0.7) == pytest.approx(0.15) and pl.tilt() == 0.0
    assert pl.contains_xy(0.5, 0.5) and not pl.contains_xy(1.2, 0.5) and pl.contains_xy(1.04, 0.5, margin=0.05)
    assert np.allclose(pl.distance(np.array([[0, 0, 0.25]])), 0.1)


def test_concurrent_readers_see_whole_snapshots():
    w = WorldModel()
    stop = threading.Event()
    bad = []

    def reader():
        while not stop.is_set():
            s = w.snapshot()
            e = s.get("locomotion_mode")
            if e is not None and e.value != f"mode{e.version}":
                bad.append(e)

    t = threading.Thread(target=reader)
    t.start()
    for i in range(1, 3000):
        w.write("locomotion_mode", f"mode{i}", float(i))
    stop.set()
    t.join()
    assert not bad


def test_restore_keeps_versions_and_drops_unknown_keys():
    w = WorldModel()
    w.write("locomotion_mode", "walk", 1.0)
    w.write("locomotion_mode", "skate", 2.0)
    entries = dict(w.snapshot())
    w2 = WorldModel()
    w2.restore({**entries, "stale_key": entries["locomotion_mode"]}, 2.0)
    assert w2.get("locomotion_mode").version == 2 and "stale_key" not in w2.snapshot()
    assert w2.write("locomotion_mode", "walk", 3.0) == 3  # versions continue: no reset on resume


def test_thermal_node_publishes_temperatures_limits_and_joint_state():
    world = WorldModel()
    node = ThermalEstimatorNode()
    walk = SyntheticWalk(0)
    _, _, q, scan = walk.sample(0)
    n = len(JOINT_NAMES)
    base = synthetic_frame(0.0, q, scan)
    hot = np.full(n, 40.0)
    tau = np.full(n, 100.0)
    for k in range(500):
        node.update(dataclasses.replace(base, stamp=0.002 * k, tau=tau, motor_temperature=hot), None, world)
    th = world.value("joint_temperature")
    js = world.value("joint_state")
    assert isinstance(th, ThermalState) and th.names == JOINT_NAMES
    assert np.all(np.abs(th.temperature - 40.0) < 1.0)  # started from the thermistors, not ambient
    params = load_thermal_params()
    expect = node.estimator.torque_limits()
    assert np.allclose(th.torque_limit, expect) and np.allclose(th.T_max, params.T_max)
    assert np.array_equal(js.tau, tau) and js.stamp == pytest.approx(0.998)
    assert world.get("joint_temperature").version == 500
    # Frames with another joint order are matched by name.
    perm = np.arange(n)[::-1]
    names = tuple(np.array(JOINT_NAMES)[perm])
    node2 = ThermalEstimatorNode(init_from_thermistor=True)
    temps = np.linspace(30, 60, n)
    node2.update(dataclasses.replace(base, joint_names=names, motor_temperature=temps[perm], tau=tau[perm]),
                 None, WorldModel())
    assert np.allclose(node2.estimator.T, temps)


def test_thermal_node_state_survives_a_restart_and_a_clock_reset():
    world = WorldModel()
    node = ThermalEstimatorNode(init_from_thermistor=False)
    walk = SyntheticWalk(0)
    _, _, q, scan = walk.sample(0)
    base = synthetic_frame(0.0, q, scan)
    tau = np.full(len(JOINT_NAMES), 150.0)
    for k in range(1000):
        node.update(dataclasses.replace(base, stamp=0.01 * k, tau=tau), None, world)
    T = node.estimator.T
    state = node.state_dict()
    fresh = ThermalEstimatorNode()
    fresh.load_state_dict(state)
    # A new backend starts its clock at 0 with cold thermistors: the restored estimate wins.
    fresh.update(dataclasses.replace(base, stamp=0.0, tau=tau * 0,
                                     motor_temperature=np.full(len(JOINT_NAMES), 25.0)), None, WorldModel())
    assert np.allclose(fresh.estimator.T, T)
    fresh.update(dataclasses.replace(base, stamp=-1.0, tau=tau), None, WorldModel())  # clock went back
    assert np.allclose(fresh.estimator.T, T)


def test_all_documented_keys_are_writable():
    w = WorldModel()
    for i, k in enumerate(KEYS):
        w.write(k, i, float(i))
    assert set(w.snapshot()) == set(KEYS)
