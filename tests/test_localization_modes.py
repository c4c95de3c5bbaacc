"""Locomotion mode switches through ``LocalizationNode`` (issue 5): walk -> drive -> walk,
walk -> skate, walk -> stand change the motion model and never reset the fused pose or its covariance.

The node is fed synthetic sensor frames and controller targets (no simulator, no camera or lidar),
so the only thing moving the estimate is the motion model; each check compares the node's state
after a 40 Hz step with the new model's own propagation of the state just before it.
"""

from __future__ import annotations

import logging
from types import SimpleNamespace

import numpy as np
import pytest

from keizoku.world_model.localization.motion_models import TABLE_4_1_GAIT, CarInput, SkateInput, WalkInput
from keizoku.world_model.localization.node import LocalizationConfig, LocalizationNode
from keizoku.world_model.store import WorldModel

DT = 0.002  # the control period


class Feed:
    """Drives a node tick by tick with a level IMU and a commanded base velocity."""

    def __init__(self):
        # Table 4.1's gait error, not the identified file's: the test must not depend on a refit
        self.node = LocalizationNode(config=LocalizationConfig(walk_error=TABLE_4_1_GAIT),
                                     initial_pose=np.array([1.0, -0.5, 1.0, 0.0, 0.0, 0.2]))
        self.world = WorldModel()
        self.t = 0.0

    def tick(self, vel=(0.0,) * 6) -> None:
        self.t += DT
        imu = SimpleNamespace(orientation=np.array([0.0, 0.0, 0.0, 1.0]))
        frame = SimpleNamespace(stamp=self.t, q=np.zeros(33), imu=imu, lidar=(), camera=())
        control = SimpleNamespace(stamp=self.t, target_base_velocity=np.asarray(vel, dtype=float),
                                  target_waist_height=1.0, support="both")
        self.node.update(frame, control, self.world)

    def run(self, seconds: float, vel=(0.0,) * 6) -> None:
        for _ in range(int(round(seconds / DT))):
            self.tick(vel)

    def until_pf_step(self, vel=(0.0,) * 6) -> float:
        """Tick until the filter's next 40 Hz propagation; returns its length [s]."""
        s0 = self.node.pf.stamp
        for _ in range(100):
            self.tick(vel)
            if self.node.pf.stamp != s0:
                return self.node.pf.stamp - s0
        raise AssertionError("no 40 Hz step within 0.2 s")

    def state(self):
        return self.node.pf.mean.copy(), self.node.pf.cov.copy()

    def switch(self, mode: str, vel=(0.0,) * 6):
        """Write the mode and run the tick that sees it; returns the filter state just after."""
        self.world.write("locomotion_mode", mode, self.t)
        self.tick(vel)
        return self.state()


WALK = (0.25, 0.0, 0.0, 0.0, 0.0, 0.1)


@pytest.fixture
def walked():
    f = Feed()
    f.run(2.0, WALK)
    f.until_pf_step(WALK)
    return f


def _assert_grew(cov_after, cov_before):
    """The covariance only grew (after - before is positive semi-definite): nothing was reset.

    Exact while the base does not move (``F_x = I`` in Eq. 4.6); a moving step also shears it.
    """
    assert np.min(np.linalg.eigvalsh(cov_after - cov_before)) > -1e-12


def test_walk_to_drive_keeps_pose_and_covariance_then_propagates_with_the_car(walked):
    f = walked
    node = f.node
    m0, P0 = f.state()
    initial = np.diag(np.square(node.config.initial_sigma))
    assert P0[0, 0] > 3 * initial[0, 0]  # two seconds of walking grew it well past the start
    fb = node.feedback
    m1, P1 = f.switch("drive")
    # the switch closed the open window with the *walk* model (one control tick of gait target 0)
    assert node.pf.model.name == "drive"
    assert np.linalg.norm(m1[:2] - m0[:2]) < 0.25 * 0.03
    _assert_grew(P1, P0)
    assert node.feedback is fb  # the VO feedback state (offset, triggers) is not reset either
    u = CarInput(pedal=0.2, steering=0.5)
    node.set_motion_input(u)
    dt = f.until_pf_step()
    want_m, want_P = node.models["drive"].propagate(m1, P1, u, dt)
    np.testing.assert_allclose(node.pf.mean, want_m, atol=1e-12)
    np.testing.assert_allclose(node.pf.cov, want_P, atol=1e-15)
    pose = f.world.value("pose")
    assert pose.mode == "drive"
    np.testing.assert_allclose(pose.mean, want_m, atol=1e-12)
    np.testing.assert_allclose(pose.cov, want_P, atol=1e-15)
    # the controller's target is ignored while driving: 1 s at pedal 0.2 goes 0.8 m
    before = node.pf.mean.copy()
    f.run(1.0, vel=(0.0,) * 6)
    assert np.linalg.norm(node.pf.mean[:2] - before[:2]) == pytest.approx(node.models["drive"].speed(0.2), rel=0.05)

    # and back to walking: the car's estimate carries on under the walk model
    m2, P2 = f.state()
    m3, P3 = f.switch("walk", WALK)
    assert node.pf.model.name == "walk"
    _assert_grew(P3, P2)
    assert np.linalg.norm(m3[:2] - m2[:2]) < node.models["drive"].speed(0.2) * 0.03
    dt = f.until_pf_step(WALK)
    want_m, want_P = node.models["walk"].propagate(m3, P3, WalkInput(np.array(WALK)), dt)
    # the node integrates the window along its arc (a sideways term v w dt / 2, 8 um here)
    np.testing.assert_allclose(node.pf.mean, want_m, atol=2e-5)
    np.testing.assert_allclose(node.pf.cov, want_P, rtol=1e-3, atol=1e-8)


def test_walk_to_skate_keeps_pose_and_covariance(walked):
    f = walked
    node = f.node
    m0, P0 = f.state()
    m1, P1 = f.switch("skate")
    assert node.pf.model.name == "skate"
    _assert_grew(P1, P0)
    assert np.linalg.norm(m1[:2] - m0[:2]) < 0.01
    node.set_motion_input(SkateInput(push_speed=1.0, time_since_push=0.0))
    f.run(1.0)
    # a 1 m/s push decaying with tau = 4 s glides v_d tau (1 - e^-1/4) = 0.885 m in 1 s
    moved = np.linalg.norm(node.pf.mean[:2] - m1[:2])
    assert moved == pytest.approx(4.0 * (1 - np.exp(-0.25)), rel=0.05)
    # moving, F_x shears the covariance (yaw into x, y), so compare sizes, not PSD order
    assert np.trace(node.pf.cov) > np.trace(P1)
    assert f.world.value("pose").mode == "skate"


def test_walk_to_stand_keeps_the_estimate_and_does_not_creep(walked):
    f = walked
    node = f.node
    m0, P0 = f.state()
    f.switch("stand")
    assert node.pf.model.name == "stand"
    m1, P1 = f.state()
    f.run(1.0)  # standing: the gait target is zero
    np.testing.assert_allclose(node.pf.mean, m1, atol=1e-12)  # no walking bias while standing
    _assert_grew(node.pf.cov, P1)
    _assert_grew(P1, P0)
    # the walk model would have crept by its forward bias over the same second
    walk = node.models["walk"]
    assert abs(walk.error.bias[0]) > 0 and np.linalg.norm(m1[:2] - m0[:2]) < 0.25 * 0.03


def test_unknown_mode_keeps_the_model_and_the_estimate(walked, caplog):
    f = walked
    node = f.node
    m0, P0 = f.state()
    with caplog.at_level(logging.WARNING, logger="keizoku.world_model.localization.node"):
        f.switch("crawl")
        f.run(0.1)
    assert node.pf.model.name == "walk" and node.mode == "walk"
    assert sum("unknown locomotion mode 'crawl'" in r.getMessage() for r in caplog.records) == 1
    _assert_grew(node.pf.cov, P0)
