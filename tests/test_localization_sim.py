"""Localization in the simulator: VO on rendered images, the PF and the virtual-scan SLAM on a
short walk in the textured room, and mode switches through the node (issue 5)."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from keizoku.benchmarks.localize import run_localization
from keizoku.world_model.localization import PoseEstimate
from keizoku.world_model.localization.motion_models import CarInput, SkateInput
from keizoku.world_model.localization.node import LocalizationNode
from keizoku.world_model.store import WorldModel


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    """Settle, then walk 1.6 m forward and 0.3 rad left in the room (about 11 s, camera and lidar on),
    recorded to Rerun (both trajectories over the maps: issue 5's "Done when")."""
    return run_localization([(1.6, 0.0, 0.3)], seed=1, record=tmp_path_factory.mktemp("rec") / "localize.rrd")


def test_vo_runs_on_rendered_images_and_drifts_little(walk):
    assert not walk.fell
    st = walk.vo_status
    failed = sum(v for k, v in st.items() if k not in ("init", "tracked", "keyframe"))
    assert st.get("tracked", 0) > 80 and failed == 0, st
    e = walk.errors["vo"]
    # 0.4 % of distance in the feasibility check; allow 2 % (4 cm over 1.6 m) and small angles
    assert math.hypot(e[-1, 0], e[-1, 1]) < 0.02 * walk.distance_m + 0.01
    assert np.max(np.abs(e[:, 3:6])) < math.radians(1.5)


def test_pf_beats_each_single_source_somewhere(walk):
    mean = {s: np.mean(np.abs(walk.errors[s]), axis=0) for s in ("gait", "vo", "pf")}
    # z and roll/pitch: the gait waist height and the IMU hold what VO lets drift
    assert mean["pf"][2] < mean["vo"][2]
    assert mean["pf"][2] < 0.01
    assert np.all(mean["pf"][3:5] < math.radians(0.5))
    # and x/y: VO's accuracy, not the gait's drift
    assert np.hypot(*mean["pf"][:2]) < max(np.hypot(*mean["gait"][:2]), 0.03)


def test_pf_slam_is_accurate_and_pose_written(walk):
    e = walk.errors["pf_slam"]
    m = np.mean(np.abs(e), axis=0)
    assert m[0] < 0.03 and m[1] < 0.03 and m[5] < 0.01 and m[2] < 0.01
    node = walk.node
    assert node.slam_ok and node.matcher.updates >= 8
    src = node.sources
    assert set(src) == {"gait", "vo", "pf", "pf_slam"}
    assert all(isinstance(v, PoseEstimate) and v.cov.shape == (6, 6) for v in src.values())


def test_recording_has_both_trajectories_and_both_maps(walk):
    """Opened with Rerun's own reader: every source's trajectory, the truth, the two maps."""
    import rerun.chunk

    from keizoku.benchmarks.localize import LocalizationRecording

    rec = walk.recording
    chunks = list(rerun.chunk.RrdReader(rec["path"]).stream())
    rows: dict[str, int] = {}
    for c in chunks:
        rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
    for entity in LocalizationRecording.ENTITIES:
        assert rows.get("/" + entity, 0) >= 2, (entity, sorted(rows))  # logged over time, not once
    assert "/world/room" in rows and "/errors/pf_slam/xy_m" in rows
    # the maps hold the room's walls: the corrected one sharp (the voxels are 2.5 cm)
    walls = rec["map_wall_error"]
    assert walls["pf_slam"]["points"] > 10000 and walls["gait"]["points"] > 10000
    assert walls["pf_slam"]["p90_m"] < 0.03
    assert walls["pf_slam"]["median_m"] <= walls["gait"]["median_m"] + 0.002


def _frame(t, vel):
    imu = SimpleNamespace(orientation=np.array([0.0, 0.0, 0.0, 1.0]))
    return SimpleNamespace(stamp=t, q=np.zeros(33), imu=imu, lidar=(), camera=()), SimpleNamespace(
        stamp=t, target_base_velocity=np.asarray(vel, dtype=float), target_waist_height=1.0, support="both")


def test_mode_switches_change_the_model_not_the_estimate():
    """walk -> drive -> walk and walk -> skate through the world model's locomotion_mode."""
    node = LocalizationNode(initial_pose=np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    world = WorldModel()
    t = 0.0

    def run(seconds, vel=(0.25, 0, 0, 0, 0, 0)):
        nonlocal t
        for _ in range(int(round(seconds / 0.002))):
            t += 0.002
            frame, control = _frame(t, vel)
            node.update(frame, control, world)

    run(2.0)
    walked = world.value("pose").mean.copy()
    assert walked[0] == pytest.approx(0.5, abs=0.02)
    world.write("locomotion_mode", "drive", t)
    node.set_motion_input(CarInput(pedal=0.1, steering=0.0))
    run(0.002)
    np.testing.assert_allclose(world.value("pose").mean[:2], walked[:2], atol=0.01)  # not reset
    assert node.pf.model.name == "drive"
    run(2.0, vel=(0, 0, 0, 0, 0, 0))  # the controller's target is ignored while driving
    driven = world.value("pose").mean.copy()
    assert driven[0] - walked[0] == pytest.approx(2.0 * node.models["drive"].speed(0.1), abs=0.05)
    world.write("locomotion_mode", "walk", t)
    run(1.0)
    assert node.pf.model.name == "walk"
    assert world.value("pose").mean[0] - driven[0] == pytest.approx(0.25, abs=0.02)
    world.write("locomotion_mode", "skate", t)
    node.set_motion_input(SkateInput(push_speed=1.0, time_since_push=0.0))
    run(1.0)
    assert node.pf.model.name == "skate"
    assert world.value("pose").mean[0] > driven[0] + 0.25 + 0.5
    assert np.all(np.isfinite(world.value("pose").cov))


def test_gait_only_localization_publishes_the_gait_odometry_and_the_map_builds_on_it():
    """``--localization gait`` (the thesis's feed-forward baseline): the pose is the gait
    generator's odometry, no SLAM correction exists, and the map and the recognisers run on that
    pose (before, nothing published a pose, the map waited for one and the door was never seen:
    every door_carry_valve trial failed at 8 s with "no 'door' target")."""
    from keizoku.executive.runner import Runner

    r = Runner("door_valve", seed=0, localization="gait", max_seconds=30.0)
    assert r.run_until(lambda run: "door" in (run.world.value("targets") or {}), timeout=12.0), \
        "no door target on the gait-only pose"
    pose = r.world.value("pose")
    assert pose.source == "gait" and r.world.value("odom_correction") is None
    assert r.world.value("map") is not None
    assert set(r.world.value("pose_sources")) == {"gait", "pf"}
