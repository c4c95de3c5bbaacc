"""The simulated robot behind RobotIO: sensors, determinism, command checks, grasp, servo-off."""

import math
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from keizoku.robot.description import total_mass
from keizoku.robot_io import CommandRejected, JointCommand
from keizoku.sim.backend import SimBackend
from keizoku.sim.robot import robot_spec, stand_posture
from keizoku.sim.sensors import LIDAR_BEAMS, NoiseConfig


def _run(sim, ticks):
    frames = []
    for _ in range(ticks):
        sim.tick()
        frames.append(sim.read())
    return frames


def test_same_seed_same_sensor_stream_bit_for_bit():
    a = _run(SimBackend("drc_indoor", seed=3), 60)
    b = _run(SimBackend("drc_indoor", seed=3), 60)
    c = _run(SimBackend("drc_indoor", seed=4), 60)
    for fa, fb in zip(a, b):
        assert np.array_equal(fa.q, fb.q) and np.array_equal(fa.tau, fb.tau)
        assert np.array_equal(fa.imu.orientation, fb.imu.orientation)
        assert all(np.array_equal(fa.wrenches[k], fb.wrenches[k]) for k in fa.wrenches)
        for sa, sb in zip(fa.lidar, fb.lidar):
            assert np.array_equal(sa.ranges, sb.ranges, equal_nan=True)
        for ia, ib in zip(fa.camera, fb.camera):
            assert np.array_equal(ia.rgb, ib.rgb) and np.array_equal(ia.depth, ib.depth, equal_nan=True)
    assert sum(len(f.lidar) for f in a) == 4 and sum(len(f.camera) for f in a) == 1
    assert not np.array_equal(a[-1].q, c[-1].q)


def test_proprioception_at_rest_is_physical():
    sim = SimBackend("flat", seed=0, lidar=False, camera=False)
    f = _run(sim, 500)[-1]
    feet = f.wrenches["left_foot"][2] + f.wrenches["right_foot"][2]
    # The floor carries everything above the two foot sensors (each foot is 2 kg below its sensor).
    assert feet == pytest.approx((total_mass() - 4.0) * 9.81, rel=0.02)
    assert np.linalg.norm(f.imu.accel - [0, 0, 9.81]) < 0.1
    assert abs(f.imu.orientation[3]) > math.cos(math.radians(1.0) / 2)
    hand = f.wrenches["left_hand"]
    assert np.linalg.norm(hand[:3]) == pytest.approx(1.3 * 9.81, rel=0.05)  # holding its hand up
    assert np.all(f.servo_on) and f.hand_state == {"left": "open", "right": "open"}


def test_lidar_and_camera_see_the_room():
    sim = SimBackend("room", seed=0, noise=NoiseConfig.none())
    frames = _run(sim, 60)
    scans = [s for f in frames for s in f.lidar]
    assert scans and all(s.ranges.shape == (LIDAR_BEAMS,) for s in scans)
    d = sim.data
    site = sim.model.site("head_lidar").id
    p, R = d.site_xpos[site], d.site_xmat[site].reshape(3, 3)
    from keizoku.sim.sensors import lidar_directions
    for s in scans:
        ok = np.isfinite(s.ranges)
        assert ok.mean() > 0.7  # the rest hit the head itself closer than the 0.1 m minimum
        pts = p + (lidar_directions(s.angles[ok], s.spin_angle) @ R.T) * s.ranges[ok, None]
        assert pts[:, 2].min() > -0.05 and pts[:, 2].max() < 3.2  # floor and ceiling bound it
    image = frames[-1].camera[0] if frames[-1].camera else [i for f in frames for i in f.camera][-1]
    assert image.rgb.shape == (320, 640, 3) and image.depth.shape == (320, 640)
    assert np.isfinite(image.depth).mean() > 0.95
    # Centre pixel depth equals a ray cast along the optical axis.
    cam = sim.model.camera("head_camera").id
    pos, xmat = d.cam_xpos[cam], d.cam_xmat[cam].reshape(3, 3)
    geomid = np.zeros(1, np.int32)
    dist = mujoco.mj_ray(sim.model, d, pos, -xmat[:, 2], None, 1, -1, geomid)
    assert image.depth[160, 320] == pytest.approx(dist, abs=0.02)
    assert image.rgb.std() > 10  # textured, not a flat colour


def test_bad_commands_are_refused_and_the_last_good_one_kept():
    sim = SimBackend("flat", seed=0, lidar=False, camera=False)
    q = stand_posture()
    sim.write(JointCommand(q_ref=q))
    bad = q.copy()
    bad[3] = np.nan
    with pytest.raises(CommandRejected, match="right_knee.*not a finite number"):
        sim.write(JointCommand(q_ref=bad))
    far = q.copy()
    far[3] = 4.0
    with pytest.raises(CommandRejected, match="right_knee.*outside its range"):
        sim.write(JointCommand(q_ref=far))
    with pytest.raises(CommandRejected, match="shape"):
        sim.write(JointCommand(q_ref=q[:5]))
    with pytest.raises(CommandRejected, match="unknown hand"):
        sim.write(JointCommand(q_ref=q, hand_close={"middle": True}))
    assert sim.commands_rejected == 4
    np.testing.assert_array_equal(sim._ctrl, q)
    _run(sim, 250)
    assert not sim.fell()


def test_grasp_engages_only_within_tolerance():
    sim = SimBackend("drc_indoor", seed=0, lidar=False, camera=False, noise=NoiseConfig.none())
    q = stand_posture()
    sim.write(JointCommand(q_ref=q, hand_close={"left": True}))
    sim.tick()
    assert sim.read().hand_state["left"] == "closed"  # nothing within reach
    sim.write(JointCommand(q_ref=q, hand_close={"left": False}))
    m, d = sim.model, sim.data
    palm = m.site("left_palm").id
    site = m.site("box_grasp_left").id
    jnt = m.joint(sim.scene.objects["box_joint"])
    adr = jnt.qposadr[0]

    def place_box(offset):
        # Put the box so that its grasp frame sits on the palm (shifted by ``offset`` in m).
        mujoco.mj_forward(m, d)
        R_palm = d.site_xmat[palm].reshape(3, 3)
        R_site_box = m.site_quat[site]
        R_sb = np.zeros(9)
        mujoco.mju_quat2Mat(R_sb, R_site_box)
        R_box = R_palm @ R_sb.reshape(3, 3).T
        p_box = d.site_xpos[palm] + np.asarray(offset) - R_box @ m.site_pos[site]
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, R_box.reshape(-1))
        d.qpos[adr:adr + 3], d.qpos[adr + 3:adr + 7] = p_box, quat
        d.qvel[jnt.dofadr[0]:jnt.dofadr[0] + 6] = 0
        mujoco.mj_forward(m, d)

    place_box([0.0, 0.0, 0.03])  # 3 cm off: too far
    assert sim.grasp_error("left")[0] == pytest.approx(0.03, abs=1e-3)
    sim.write(JointCommand(q_ref=q, hand_close={"left": True}))
    assert sim.read().hand_state["left"] in ("open", "closed")
    sim.tick()
    assert sim.read().hand_state["left"] == "closed"
    sim.write(JointCommand(q_ref=q, hand_close={"left": False}))
    place_box([0.0, 0.0, 0.01])  # 1 cm off: within reach
    sim.write(JointCommand(q_ref=q, hand_close={"left": True}))
    sim.tick()
    assert sim.read().hand_state["left"] == "holding"
    z0 = d.xpos[m.body("box").id][2]
    _run(sim, 200)  # the weld holds the box up against gravity
    assert d.xpos[m.body("box").id][2] == pytest.approx(z0, abs=0.03)  # held, not dropped
    sim.write(JointCommand(q_ref=q, hand_close={"left": False}))
    sim.tick()
    assert sim.read().hand_state["left"] == "open"


def test_hot_axis_servo_off_while_the_others_hold():
    sim = SimBackend("flat", seed=0, lidar=False, camera=False)
    knee = sim.joint_names.index("left_knee")
    sim.thermal.trip_c[knee] = sim.thermal.ambient_c + 0.01  # a limit just above ambient: trips at once
    frames = _run(sim, 400)
    f = frames[-1]
    assert not f.servo_on[knee] and f.servo_on.sum() == len(f.servo_on) - 1
    assert abs(f.tau[knee]) < 5.0  # no current in the tripped axis
    other = sim.joint_names.index("right_elbow")
    q_before = frames[50].q[other]
    q = stand_posture()
    q[other] += 0.3  # the driver holds the others where they are, ignoring new commands
    sim.write(JointCommand(q_ref=q))
    f = _run(sim, 200)[-1]
    assert f.q[other] == pytest.approx(q_before, abs=0.01)


def test_malformed_robot_description_is_one_line(tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'/><joint name='j' type='revolute'>")
    with pytest.raises(ValueError) as err:
        robot_spec(bad)
    assert "malformed" in str(err.value) and "\n" not in str(err.value)


def test_cli_unknown_scene_is_one_line_error():
    out = subprocess.run([sys.executable, "-m", "keizoku.cli", "sim", "--scene", "moon"],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0
    assert "unknown scene 'moon'" in out.stderr and "drc_indoor" in out.stderr


def test_cli_sim_prints_a_summary_line():
    out = subprocess.run([sys.executable, "-m", "keizoku.cli", "sim", "--scene", "flat", "--seconds", "0.5",
                          "--no-sensors"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("\n") == 1 and "robot standing" in out.stdout


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(10))
def test_stands_60s_in_drc_indoor(seed):
    sim = SimBackend("drc_indoor", seed=seed, lidar=False, camera=False)
    start = sim.ground_truth().base_position.copy()
    for k in range(30000):
        sim.tick()
        if k % 2500 == 0:
            assert not sim.fell(), f"fell at {sim.time:.1f} s"
    gt = sim.ground_truth()
    assert not sim.fell()
    assert np.linalg.norm(gt.base_position[:2] - start[:2]) < 0.02
