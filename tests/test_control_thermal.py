"""The thermal torque limiter keeps a held high load under T_max (acceptance, issue 3; thesis ch. 3 §6.2).

The load: the robot holds the 4 kg box in both hands and squeezes it, its palm targets 2.5 cm into
the box on each side (``keizoku.benchmarks.thermal_limit``): about 180 N m on each shoulder roll,
held with nothing that slides or tips to relax it. The limiter gets Eq. 3.14's limits from the
lumped estimator identified on the plant's winding.

**Shortened thermal time scale: 60x** (the simulator's thermal plant and the estimator run one
thermal minute per sim second; the limiter's torque loop runs on physics time). The 12 s hold is
12 thermal minutes, about 3 time constants of the arm drives. The plant's winding temperatures are
ground truth, read for scoring only.
"""

import pytest

from keizoku.benchmarks.thermal_limit import limiter_experiment


@pytest.mark.slow
def test_limiter_keeps_a_held_squeeze_below_t_max():
    r = limiter_experiment(seed=0)
    on = r["with_limiter"]
    # Without the limiter the squeeze is held at full torque until the hottest winding passes T_max
    # (in this run it goes on to the drive's own 150 degC cut-off, which servos the shoulder off).
    assert r["peak_torque_nm_without"] > 1.4 * r["continuous_torque_nm"]
    assert r["peak_winding_c_without"] > r["T_max_c"] + 20.0
    # With it every winding stays under T_max, no drive trips, the robot stands with the box in
    # its hands, and the squeeze goes on at what the joint can hold (about its continuous torque).
    assert not on["fell"] and on["box_held"]
    assert on["tripped"] == []
    assert on["max_winding_margin_c"] < 0.0  # every joint: peak winding below its T_max
    assert on["peak_estimate_c"] <= r["T_max_c"] + 0.5
    assert r["held_torque_nm_with"] == pytest.approx(r["continuous_torque_nm"], rel=0.1)
    assert r["held_torque_nm_with"] < 0.75 * r["peak_torque_nm_without"]
