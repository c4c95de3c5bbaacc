"""Balance feedback on the foot force/torque sensors and the IMU (ours; PlaCo's IK never reads the robot).

A robot with stiff position servos and flat feet is, to the planner, a kinematic chain bolted to
the floor: what it cannot command is the whole body rotating about a sole edge once the real ZMP
leaves the foot, which is how model error (a LIPM plan for a multi-body robot, landing impacts,
pushes, a carried box) ends in a fall. Open loop the walk here was on a knife edge: two runs that
differed by one control tick in when a support switched, one walked 2.2 m and one fell. The
stabiliser closes two loops, in the way of hrpsys-base's (Kajita et al. 2010):

1. **DCM tracking through the ZMP.** The IMU's tilt of the pelvis relative to the commanded
   model, acting on the CoM's lever about the feet, is the part of the divergent component of
   motion (capture point) the servos did not command: ``e = theta x r + (w x r) / omega``. The
   desired ZMP is ``p_d = p_ref + k_zmp * e`` (``k_zmp = 1 + k/omega`` makes ``e`` decay at rate
   ``k``), clamped into the support polygon.
2. **Ankle damping control.** Each foot in contact gets the desired CoP share of ``p_d`` and
   complies about its sole axes so its measured moment tracks that reference:
   ``d(theta)/dt = (m_meas - m_des) / D - theta / T``; ``theta`` is added to the ankle pitch and
   roll references. The ankles then behave as torque sources, the landing foot settles flat
   instead of rocking on an edge, and moving the CoP is what rotates the body back.
3. **Foot force difference control** in double support (Kajita et al. 2010, Sec. III-C; hrpsys's
   ``zctrl``): the desired ZMP splits the vertical load between the feet in proportion to where it
   lies between them; the feet's relative height ``dz = z_left - z_right`` is controlled so that
   the measured split follows, ``d(dz)/dt = K_fz ((f_L - f_R) - (f_L,d - f_R,d)) - dz / T_fz``,
   applied as ``+dz/2`` / ``-dz/2`` on the soles' height references. ``f`` are the floor's
   reactions (positive up): an overloaded foot (the floor higher under it than planned) is raised.
   (Written with forces the feet exert on the floor, ``K ((f_L,d - f_R,d) - (f_L - f_R))``, it is
   the same law; with reactions that sign lowers the overloaded foot: standing on a foot planned
   1 cm high, it drove dz to its clamp and the robot fell within a second.) A foothold a
   centimetre or two off its planned height is otherwise a stiff leg carrying the whole body
   while the other sole hangs. The correction is held in single support and handed over to the
   gait's per-foot height offsets at each lift-off and at the walk's end (``GaitGenerator.step``).
   It runs only while walking: standing, the feet are already where the last touchdowns found
   them, and with hands on a valve rim the desired ZMP does not know the rim's force, so the
   control tilted the body to even the loads and spoilt the hand's arc (turn_valve, valve scene
   seed 0, abandoned the wheel after 30 deg: the arc's circle fit 2.8 mm rms against 0.5 mm
   without it). **It is on by default** (``force_difference``). With it on while walking only,
   the valve trial used to fall short (0.90 turns, or 238 deg earlier). Why, measured tick by tick
   against the same trial with it off (seed 0): the walk's last double support leaves a residual
   ``dz`` that is folded into the standing feet (0.8 mm: left -0.7 mm, right +0.2 mm), and the
   robot stands 0.2 deg rolled instead of 0.0; the first two strokes were the same within a
   degree. In the third, the arm, which reached the lowest grip marks at full stretch (elbow
   0.0-0.1 rad) from turn_valve's 0.55 m stance, bent its elbow the other way (to its +60 deg
   limit instead of toward -70 deg), could not follow the rim, and the held rim dragged the body
   (870 N at the wrist, the feet slid 1.3 cm, the count ran 47 deg ahead of the wheel). The
   correction was only the hair that tipped a singular arm: from a 0.48 or 0.50 m stance (elbow
   -0.9 rad at the grasp at 0.48 m) the trial turns a full turn with it on, seeds 0-4 (turn_valve's
   ``STANCE_DISTANCE`` notes). Touchdown
   adaptation alone walks footholds 2-3 cm off their height (``tests/test_control_landing.py``),
   except every footstep of a step walk 2 cm off, which needs this as well; ``keizoku run
   step_valve --seed 0`` with it on walked the step and reached the valve; off, as with neither
   remedy, it fell at t = 12.6 s.

Feeding back the *kinematic* CoM (measured joints) instead was tried first: the commanded motion
itself is then in the loop with gain k(1 + s/omega) through the servos, which oscillated at once;
so was shifting the IK's CoM target by ``e``, which rocked the robot (moving the body fast makes
the ZMP jump the other way first). Both are documented in the issue note.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class StabilizerParams:
    k_zmp: float = 1.6  # desired-ZMP gain on the DCM error (1 + k/omega with k ~ 2 1/s)
    damping: float = 800.0  # N m s/rad: ankle compliance about the sole axes
    return_time: float = 1.0  # s: the compliance offset relaxes to zero at this rate
    max_ankle_offset: float = 0.12  # rad
    contact_force: float = 80.0  # N: below this a foot is not controlled (in the air)
    zmp_margin: float = 0.02  # m inside the sole for the desired CoP
    foot_length: float = 0.25
    foot_width: float = 0.14
    # Foot force difference control (double support).
    force_difference_gain: float = 1.0e-4  # m/(N s): K_fz (about 0.1 m/s for 1000 N of error)
    force_difference_time: float = 1.0  # s: T_fz, the correction's return to the plan
    max_foot_height_difference: float = 0.04  # m: |dz| (each foot +-2 cm)
    force_difference: bool = True  # see the module notes (turn_valve, step_valve)
    enabled: bool = True


def damping_step(theta: tuple, m_meas: tuple, m_des: tuple, damping: float, return_time: float,
                 dt: float, limit: float) -> tuple[float, float]:
    """One step of ankle damping control: d(theta)/dt = (m_meas - m_des)/D - theta/T (roll, pitch)."""
    out = []
    for th, mm, md in zip(theta, m_meas, m_des):
        th = th + dt * ((mm - md) / damping - th / return_time)
        out.append(min(limit, max(-limit, th)))
    return out[0], out[1]


def force_difference_step(dz: float, f_left: float, f_right: float, share_left: float, gain: float,
                          time_constant: float, dt: float, limit: float) -> float:
    """One step of foot force difference control (Kajita et al. 2010).

    ``d(dz)/dt = K ((f_L - f_R) - (f_L,d - f_R,d)) - dz / T`` with the desired split
    ``f_L,d = share_left (f_L + f_R)``, ``f_R,d = (1 - share_left) (f_L + f_R)``; ``dz`` is
    ``z_left - z_right`` of the sole height references [m], ``f`` the floor's vertical reactions [N].
    """
    total = f_left + f_right
    err = (f_left - f_right) - (2.0 * share_left - 1.0) * total
    dz = dz + dt * (gain * err - dz / time_constant)
    return min(limit, max(-limit, dz))


def clamp_to_sole(p, center, yaw: float, half_length: float, half_width: float) -> tuple[float, float]:
    """Nearest point to ``p`` inside a sole rectangle (world x, y)."""
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = p[0] - center[0], p[1] - center[1]
    lx = min(half_length, max(-half_length, c * dx + s * dy))
    ly = min(half_width, max(-half_width, -s * dx + c * dy))
    return center[0] + c * lx - s * ly, center[1] + s * lx + c * ly


def moment_for_cop(cop, center, yaw: float, fz: float) -> tuple[float, float]:
    """Sole-frame moment (mx, my) about the sole centre that puts the CoP at ``cop``."""
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = cop[0] - center[0], cop[1] - center[1]
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    return fz * ly, -fz * lx


@dataclass
class StabilizerOutput:
    zmp_desired: np.ndarray
    ankle_offsets: dict = field(default_factory=dict)  # side -> (roll, pitch) rad
    foot_height_difference: float = 0.0  # m: dz = z_left - z_right correction


class Stabilizer:
    """DCM-to-ZMP feedback realised by ankle damping control on the foot F/T sensors."""

    def __init__(self, params: StabilizerParams | None = None):
        self.params = params or StabilizerParams()
        self.theta = {"left": (0.0, 0.0), "right": (0.0, 0.0)}  # (roll, pitch) rad
        self.dz = 0.0  # m: foot force difference control's z_left - z_right
        self.last = StabilizerOutput(np.zeros(2), dict(self.theta))

    def foot_height_correction(self) -> tuple[float, float]:
        """(left, right) sole height corrections [m] for the next IK targets: +-dz/2."""
        return 0.5 * self.dz, -0.5 * self.dz

    def reset_foot_height(self) -> None:
        """The correction was taken over by the feet's height offsets (at lift-off)."""
        self.dz = 0.0

    def update(self, zmp_ref: np.ndarray, dcm_error: np.ndarray, feet: dict, wrenches: dict,
               dt: float, walking: bool = True) -> StabilizerOutput:
        """Advance the controller.

        Args:
            zmp_ref: (2,) planned ZMP, gait frame.
            dcm_error: (2,) measured DCM displacement the servos did not command.
            feet: side -> 4x4 planned sole pose (gait frame).
            wrenches: ``"left_foot"``/``"right_foot"`` -> measured (6,) wrench in the sole frame.
            walking: foot force difference control runs only while walking (see the module notes).
        """
        p = self.params
        hl, hw = p.foot_length / 2 - p.zmp_margin, p.foot_width / 2 - p.zmp_margin
        # Python floats throughout: numpy scalar indexing costs more than the arithmetic here.
        centers, yaws, fz, moments = {}, {}, {}, {}
        for s, T in feet.items():
            (r00, _, _, x), (r10, _, _, y) = T[:2].tolist()
            centers[s] = (x, y)
            yaws[s] = math.atan2(r10, r00)
            _, _, fz[s], mx, my, _ = wrenches[f"{s}_foot"].tolist()
            moments[s] = (mx, my)
        contact = [s for s in feet if fz[s] > p.contact_force]
        k = p.k_zmp if p.enabled else 0.0
        p_d = (float(zmp_ref[0]) + k * float(dcm_error[0]), float(zmp_ref[1]) + k * float(dcm_error[1]))
        # Desired CoP of each foot in contact: the desired ZMP clamped to that sole, or, in double
        # support, the ZMP's offset from the line between the soles applied to each sole.
        cops = {}
        if len(contact) == 1:
            s = contact[0]
            cops[s] = p_d = clamp_to_sole(p_d, centers[s], yaws[s], hl, hw)
        elif len(contact) == 2:
            (ax, ay), (bx, by) = centers["left"], centers["right"]
            abx, aby = ax - bx, ay - by
            t = ((p_d[0] - bx) * abx + (p_d[1] - by) * aby) / max(abx * abx + aby * aby, 1e-9)
            t = min(1.0, max(0.0, t))
            ox, oy = p_d[0] - (bx + t * abx), p_d[1] - (by + t * aby)
            for s in contact:
                cx, cy = centers[s]
                cops[s] = clamp_to_sole((cx + ox, cy + oy), centers[s], yaws[s], hl, hw)
            if p.enabled and p.force_difference and walking:
                # The desired ZMP at t along right -> left asks the left foot for share t of the load.
                self.dz = force_difference_step(self.dz, fz["left"], fz["right"], t, p.force_difference_gain,
                                                p.force_difference_time, dt, p.max_foot_height_difference)
        offsets = {}
        for s in feet:
            if s in cops and p.enabled:
                m_des = moment_for_cop(cops[s], centers[s], yaws[s], fz[s])
                self.theta[s] = damping_step(self.theta[s], moments[s], m_des, p.damping,
                                             p.return_time, dt, p.max_ankle_offset)
            else:  # in the air: relax so the foot lands flat
                decay = 1.0 - 5.0 * dt / p.return_time
                self.theta[s] = (self.theta[s][0] * decay, self.theta[s][1] * decay)
            offsets[s] = self.theta[s]
        p_d = np.array(p_d)
        self.last = StabilizerOutput(p_d, offsets, self.dz)
        return self.last
