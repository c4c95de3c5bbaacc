"""Shared manipulation helpers: grasp frames, reach-and-grasp with a checked grasp, arcs about an axis.

Small and controller-level on purpose (``turn_valve`` uses all of it; ``open_door`` and ``carry``
may import what fits). Everything is in the controller's gait frame, poses are 4x4 arrays, and the
palm frame follows the scenes' grasp-site convention: z = the palm normal pointing *into* the
object (the approach direction), x = the direction the fingers extend.

* Frames: :func:`frame_from_axes`, :func:`standoff` (a pose backed off along its palm normal),
  :func:`rotate_about_axis` and :func:`arc_path` (a palm pose swept about a hinge, a valve's or a
  lever's axis, as waypoints for ``ControllerHandle.move_hand_path``).
* :func:`angle_about_axis` and :class:`AngleTracker`: the signed angle of a point about an axis
  and its unwrapped history - thesis Eq. 5.1 with the atan2 the summary's note asks for; a skill
  feeds it the *measured* palm (``ControllerHandle.measured_palm_pose``) to know how far the object
  it holds has really turned, without the simulator.
* :func:`fit_circle`: the circle a held rim or lever makes the measured palm sweep, i.e. the true
  axis's position from the hand's own motion (refines a recognised centre).
* :func:`moment_about_axis` and :func:`sensor_position`: the wrist F/T wrench's moment about an
  axis, taken at the sensor (the load a turning hand feels: a rim's friction, a lever's spring).
* :class:`ReachGrasp`: one grasp as a non-blocking sequence a skill ticks from its ``step()``:
  optional via poses, the pre-grasp stand-off, a straight Cartesian approach along the palm normal
  with the hand's Eq. 5.3 impedance on (the palm is commanded a few millimetres past the surface
  so contact, not the model, seats it), close, then a *tug test*: pull back a centimetre and
  require the wrist F/T to feel the object hold the hand, then return to the grasp pose. A grasp
  counts only when the hand reports ``holding`` and the tug is felt (on the valve rim: 40-55 N
  against 0 +- 0.5 N on air); otherwise it fails with a one-line reason (a missed grasp carries
  no load, whatever the hand reports). :class:`GraspParams` holds its timings and thresholds.

No simulator import here; the object models (where the grasp frames are) belong to the skills.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import py_trees

Status = py_trees.common.Status

HANDS = ("left", "right")


# --------------------------------------------------------------------------------------------------
# frames
# --------------------------------------------------------------------------------------------------
def frame_from_axes(x: Sequence[float], z: Sequence[float], origin: Sequence[float]) -> np.ndarray:
    """A right-handed pose with z along ``z`` and x as close to ``x`` as orthogonality allows."""
    z = np.asarray(z, dtype=float)
    z = z / np.linalg.norm(z)
    x = np.asarray(x, dtype=float)
    x = x - (x @ z) * z
    n = np.linalg.norm(x)
    if n < 1e-9:
        raise ValueError("frame_from_axes: x is parallel to z")
    x = x / n
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, np.cross(z, x), z
    T[:3, 3] = origin
    return T


def standoff(T: np.ndarray, distance: float) -> np.ndarray:
    """``T`` moved ``distance`` back along its own z (the palm normal): a pre-grasp stand-off."""
    out = np.array(T, dtype=float)
    out[:3, 3] -= distance * out[:3, 2]
    return out


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.asarray(axis, dtype=float)
    k = k / np.linalg.norm(k)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def rotate_about_axis(T: np.ndarray, centre: Sequence[float], axis: Sequence[float], angle: float) -> np.ndarray:
    """The pose ``T`` rotated by ``angle`` (right hand about ``axis``) about the line through ``centre``."""
    R = _axis_rotation(np.asarray(axis, dtype=float), angle)
    c = np.asarray(centre, dtype=float)
    out = np.eye(4)
    out[:3, :3] = R @ np.asarray(T)[:3, :3]
    out[:3, 3] = c + R @ (np.asarray(T)[:3, 3] - c)
    return out


def arc_path(T_start: np.ndarray, centre: Sequence[float], axis: Sequence[float], angle: float,
             max_step: float = math.radians(10.0)) -> list[np.ndarray]:
    """Waypoints sweeping ``T_start`` by ``angle`` about the axis, at most ``max_step`` apart.

    The controller interpolates each segment linearly (position) and geodesically (rotation);
    10 deg steps on a 0.2 m radius keep the chord within 1 mm of the arc.
    """
    n = max(1, math.ceil(abs(angle) / max_step))
    return [rotate_about_axis(T_start, centre, axis, angle * k / n) for k in range(1, n + 1)]


def angle_about_axis(point: Sequence[float], centre: Sequence[float], axis: Sequence[float],
                     reference: Sequence[float]) -> float:
    """Signed angle [rad] of ``point`` about ``axis`` through ``centre``, from ``reference``.

    Thesis Eq. 5.1 gives the crank angle as arccos of the hand position against the wheel's x
    axis; arccos has no sign, so (as the summary's note says) this takes atan2 of the position
    projected into the wheel plane: positive is right-handed about ``axis``.
    """
    k = np.asarray(axis, dtype=float)
    k = k / np.linalg.norm(k)
    u = np.asarray(reference, dtype=float)
    u = u - (u @ k) * k
    u = u / np.linalg.norm(u)
    v = np.cross(k, u)
    p = np.asarray(point, dtype=float) - np.asarray(centre, dtype=float)
    return math.atan2(float(p @ v), float(p @ u))


@dataclass
class AngleTracker:
    """The unwrapped angle of Eq. 5.1: the integer n chosen so each reading is nearest the last."""

    angle: float | None = None

    def update(self, wrapped: float) -> float:
        if self.angle is None:
            self.angle = wrapped
        else:
            self.angle += (wrapped - self.angle + math.pi) % (2 * math.pi) - math.pi
        return self.angle


@functools.cache
def sensor_in_palm(side: str) -> tuple[float, float, float]:
    """Position of the wrist F/T sensor frame (URDF ``*_hand``) in the palm frame [m].

    Both frames hang rigidly from the wrist-roll link, so this is a constant of the robot
    description (read from the URDF with Pinocchio): the point the wrench's moment is taken about.
    """
    import pinocchio as pin

    from keizoku.robot.description import URDF_PATH

    model = pin.buildModelFromUrdf(str(URDF_PATH))
    data = model.createData()
    pin.framesForwardKinematics(model, data, pin.neutral(model))
    T = data.oMf[model.getFrameId(f"{side}_palm")].inverse() * data.oMf[model.getFrameId(f"{side}_hand")]
    return tuple(float(v) for v in T.translation)


def sensor_position(T_palm: np.ndarray, side: str) -> np.ndarray:
    """Where the wrist F/T sensor is when the palm is at ``T_palm``."""
    return np.asarray(T_palm)[:3, 3] + np.asarray(T_palm)[:3, :3] @ np.array(sensor_in_palm(side))


def fit_circle(points: Sequence[Sequence[float]], centre: Sequence[float], axis: Sequence[float]
               ) -> tuple[np.ndarray, float, float]:
    """Circle through ``points`` in the plane through ``centre`` normal to ``axis`` (least squares).

    An algebraic (Kasa) fit of the points projected into the plane: returns the fitted centre
    (3,) in that plane, the radius and the RMS radial residual [m]. A hand holding a rim (or a
    lever) sweeps a circle about the true axis, so this refines a recognised centre from the
    hand's own measured motion.
    """
    k = np.asarray(axis, dtype=float)
    k = k / np.linalg.norm(k)
    c0 = np.asarray(centre, dtype=float)
    u = np.cross(k, [0.0, 0.0, 1.0]) if abs(k[2]) < 0.9 else np.cross(k, [1.0, 0.0, 0.0])
    u = u / np.linalg.norm(u)
    v = np.cross(k, u)
    P = np.asarray(points, dtype=float) - c0
    if len(P) < 3:
        raise ValueError("fit_circle needs at least 3 points")
    x, y = P @ u, P @ v
    A = np.column_stack([x, y, np.ones_like(x)])
    (a, b, cc), *_ = np.linalg.lstsq(A, x * x + y * y, rcond=None)
    xc, yc = a / 2, b / 2
    radius = math.sqrt(max(cc + xc * xc + yc * yc, 0.0))
    rms = float(np.sqrt(np.mean((np.hypot(x - xc, y - yc) - radius) ** 2)))
    return c0 + xc * u + yc * v, radius, rms


def moment_about_axis(wrench: Sequence[float], point: Sequence[float], centre: Sequence[float],
                      axis: Sequence[float]) -> float:
    """Moment [N m] about the axis through ``centre`` of a wrench (force, moment) acting at ``point``."""
    w = np.asarray(wrench, dtype=float)
    k = np.asarray(axis, dtype=float)
    k = k / np.linalg.norm(k)
    r = np.asarray(point, dtype=float) - np.asarray(centre, dtype=float)
    return float(k @ (np.cross(r, w[:3]) + w[3:6]))


# --------------------------------------------------------------------------------------------------
# reach and grasp
# --------------------------------------------------------------------------------------------------
@dataclass
class GraspParams:
    """Timing and thresholds of :class:`ReachGrasp` (SI units).

    Attributes:
        standoff: pre-grasp distance back along the palm normal [m].
        push_in: the approach target lies this far past the grasp frame, into the object, so the
            palm ends on the surface by contact (the impedance yields) rather than short of it.
        via_time: seconds per via pose (a transfer from rest, a planned path).
        pregrasp_time: seconds to the pre-grasp stand-off.
        approach_time: seconds of the straight approach.
        settle_time: seconds to let contact settle before closing.
        close_time: seconds for the fingers to close.
        tug: how far to pull back along the palm normal to test the grasp [m] (0: no tug test).
        tug_time: seconds of the pull (and as long again holding it).
        min_tug_force: force [N] toward the object the wrist must feel during the tug: a held
            object holds the hand back (about the impedance stiffness times ``tug``), free air not.
        contact_force: a push along the normal above this [N] at the end of the approach means
            the palm is on the surface: the grasp frame is moved to where the measured palm is
            along the normal (at most ``standoff``), so what follows does not keep pressing
            into the object by the model's depth error (a robot pushing a wall slides its feet).
        impedance: hand impedance (Eq. 5.3) on from the approach on, so contact does not fight the
            model error; left on after the grasp (the caller turns it off after releasing).
    """

    standoff: float = 0.08
    push_in: float = 0.005
    via_time: float = 1.5
    pregrasp_time: float = 1.5
    approach_time: float = 1.0
    settle_time: float = 0.3
    close_time: float = 0.2
    tug: float = 0.01
    tug_time: float = 0.4
    min_tug_force: float = 15.0
    contact_force: float = 5.0
    impedance: bool = True


@dataclass
class GraspOutcome:
    """What :class:`ReachGrasp` found: the hand's report, the tug force, the palm's contact force and
    the depth correction [m] (how far along the palm normal the surface was felt past the model's)."""

    hand_state: str = "open"
    tug_force: float = 0.0
    contact_force: float = 0.0
    depth_correction: float = 0.0
    reason: str = ""


class ReachGrasp:
    """One grasp as a ticked sequence: via poses, pre-grasp, approach, close, tug test.

    ``update(now)`` returns RUNNING until it ends with SUCCESS (the hand holds and the tug is
    felt) or FAILURE (``reason`` says why: a missed grasp, the hand never reached). The hand is
    left closed at the grasp pose on success and open at the grasp pose on failure; the caller
    retracts.

    Args:
        controller: the skill's ``ControllerHandle``.
        side: "left" or "right".
        T_grasp: the grasp frame (gait frame), palm z into the object.
        params: :class:`GraspParams`.
        via: poses (gait frame) to pass through before the pre-grasp, e.g. a planned transfer.
        skip_pregrasp: the palm already is at the pre-grasp (a regrasp after a retract).
    """

    def __init__(self, controller, side: str, T_grasp: np.ndarray, params: GraspParams | None = None,
                 via: Sequence[np.ndarray] = (), skip_pregrasp: bool = False):
        if side not in HANDS:
            raise ValueError(f"unknown hand {side!r}; known: {', '.join(HANDS)}")
        self.c = controller
        self.side = side
        self.T_grasp = np.array(T_grasp, dtype=float)
        self.p = params or GraspParams()
        self.via = [np.array(T, dtype=float) for T in via]
        self.skip_pregrasp = skip_pregrasp
        self.phase = "idle"
        self.reason = ""
        self.outcome = GraspOutcome()
        self._t_phase = 0.0
        self._tug_samples: list[float] = []

    @property
    def T_pregrasp(self) -> np.ndarray:
        return standoff(self.T_grasp, self.p.standoff)

    def _enter(self, phase: str, now: float) -> None:
        self.phase = phase
        self._t_phase = now

    def start(self, now: float) -> None:
        waypoints, durations = list(self.via), [self.p.via_time] * len(self.via)
        if not self.skip_pregrasp:
            waypoints.append(self.T_pregrasp)
            durations.append(self.p.pregrasp_time)
        self.c.release(self.side)
        if waypoints:
            self.c.move_hand_path(self.side, waypoints, durations)
        self._enter("transfer", now)

    def _normal_force(self) -> float:
        """The wrist's force along the palm normal (toward the object: positive)."""
        return float(self.c.wrist_wrench(self.side)[:3] @ self.T_grasp[:3, 2])

    def update(self, now: float) -> Status:
        c, p, side = self.c, self.p, self.side
        dt = now - self._t_phase
        if self.phase == "transfer":
            if c.hand_done(side):
                if p.impedance:
                    c.set_hand_impedance(side, True)
                c.move_hand(side, standoff(self.T_grasp, -p.push_in), p.approach_time)
                self._enter("approach", now)
        elif self.phase == "approach":
            if c.hand_done(side) and dt >= p.approach_time + p.settle_time:
                # Contact pushes the palm back (toward the robot): negative along the normal.
                self.outcome.contact_force = -self._normal_force()
                if self.outcome.contact_force > p.contact_force:
                    p_palm = c.measured_palm_pose(side)[:3, 3]
                    e = float((p_palm - self.T_grasp[:3, 3]) @ self.T_grasp[:3, 2])
                    e = max(-p.standoff, min(p.standoff, e))
                    self.T_grasp[:3, 3] += e * self.T_grasp[:3, 2]
                    self.outcome.depth_correction = e
                c.grasp(side)
                self._enter("close", now)
        elif self.phase == "close":
            if dt >= p.close_time:
                self.outcome.hand_state = c.hand_state(side)
                if p.tug <= 0.0:
                    return self._finish(self.outcome.hand_state == "holding", now)
                c.move_hand(side, standoff(self.T_grasp, p.tug), p.tug_time)
                self._tug_samples = []
                self._enter("tug", now)
        elif self.phase == "tug":
            if dt >= p.tug_time:
                # The object holds the hand back: the wrist feels a pull toward it (+ normal).
                self._tug_samples.append(self._normal_force())
            if dt >= 2 * p.tug_time:
                self.outcome.tug_force = float(np.mean(self._tug_samples)) if self._tug_samples else 0.0
                c.move_hand(side, self.T_grasp, p.tug_time)  # back to the grasp pose, unloaded
                held = self.outcome.hand_state == "holding" and c.hand_state(side) == "holding"
                if not (held and self.outcome.tug_force >= p.min_tug_force):
                    return self._finish(False, now)
                self._enter("reseat", now)
        elif self.phase == "reseat" and c.hand_done(side):
            return self._finish(c.hand_state(side) == "holding", now)
        return Status.RUNNING if self.phase not in ("done", "failed") else (
            Status.SUCCESS if self.phase == "done" else Status.FAILURE)

    def _finish(self, ok: bool, now: float) -> Status:
        o = self.outcome
        if ok:
            self._enter("done", now)
            return Status.SUCCESS
        if o.hand_state != "holding":
            why = f"the hand closed on nothing (hand {o.hand_state}"
        else:
            why = f"the hand reports holding but the tug was not felt (hand {o.hand_state}"
        self.reason = (f"missed grasp: {why}, tug {o.tug_force:.1f} N of {self.p.min_tug_force:.0f} N needed, "
                       f"contact {o.contact_force:.1f} N)")
        o.reason = self.reason
        self.c.release(self.side)
        self._enter("failed", now)
        return Status.FAILURE
