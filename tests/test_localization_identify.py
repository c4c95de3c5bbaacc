"""Velocity-error identification (``keizoku identify velocity-error``, thesis §4.3, Eqs. 4.7-4.9):
the window fit on synthetic walks with a known error, and the parameter file LocalizationNode loads.

The simulated identification walk itself (about a minute of CPU) is left to the tool; these tests
check its maths and its file.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from keizoku.world_model.localization.motion_models import (
    SIM_GAIT, VelocityError, fit_velocity_error, load_velocity_error, pose_to_matrix, save_velocity_error,
    velocity_error_windows)
from keizoku.world_model.localization.node import LocalizationConfig, LocalizationNode


def _synthetic_walk(bias, sigma_window, seconds=400.0, dt=0.01, seed=0):
    """A planar walk: commanded forward/turn velocities, the truth moving at command + bias + a
    per-window random error (constant within each 1 s window)."""
    rng = np.random.default_rng(seed)
    n = int(round(seconds / dt))
    stamps = np.arange(n + 1) * dt
    cmd = np.zeros((n + 1, 6))
    cmd[:, 0] = 0.2 + 0.05 * np.sin(stamps / 7.0)
    cmd[:, 5] = 0.1 * np.sin(stamps / 11.0)
    per = int(round(1.0 / dt))
    err = np.repeat(rng.standard_normal((n // per + 1, 6)) * sigma_window, per, axis=0)[: n + 1] + bias
    x = np.zeros(6)
    T = [pose_to_matrix(x)]
    for i in range(n):
        v = cmd[i] + err[i]
        c, s = math.cos(x[5]), math.sin(x[5])
        x = x + dt * np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2], 0.0, 0.0, v[5]])
        T.append(pose_to_matrix(x))
    return stamps, np.array(T), cmd


def test_windows_recover_a_known_bias_and_spread():
    bias = np.array([0.006, 0.001, 0.0, 0.0, 0.0, -0.002])  # Table 4.1's gait and VO biases
    sigma_w = np.array([0.02, 0.03, 0.0, 0.0, 0.0, 0.01])
    stamps, T, cmd = _synthetic_walk(bias, sigma_w)
    e = velocity_error_windows(stamps, T, cmd, window=1.0)
    assert e.shape == (399, 6) or e.shape == (400, 6)
    np.testing.assert_allclose(e.mean(axis=0)[[0, 1, 5]], bias[[0, 1, 5]], atol=0.004)
    np.testing.assert_allclose(e.std(axis=0)[[0, 1, 5]], sigma_w[[0, 1, 5]], rtol=0.15)
    fit = fit_velocity_error(e, window=1.0, step=0.025, widen=1.5)
    # per 25 ms step: sigma_window sqrt(1 / 0.025), widened 1.5x (Eq. 4.8's white noise)
    np.testing.assert_allclose(np.array(fit.sigma)[[0, 1, 5]], sigma_w[[0, 1, 5]] * math.sqrt(40) * 1.5, rtol=0.15)
    assert fit.sigma[2] < 1e-6 and fit.sigma[3] < 1e-6


def test_a_perfect_gait_has_no_error():
    stamps, T, cmd = _synthetic_walk(np.zeros(6), np.zeros(6), seconds=30.0)
    fit = fit_velocity_error(velocity_error_windows(stamps, T, cmd), 1.0)
    assert max(abs(b) for b in fit.bias) < 2e-3 and max(fit.sigma) < 0.03


def test_too_little_walking_is_refused():
    stamps, T, cmd = _synthetic_walk(np.zeros(6), np.zeros(6), seconds=1.5)
    with pytest.raises(ValueError, match="at least two 1 s windows"):
        fit_velocity_error(velocity_error_windows(stamps, T, cmd), 1.0)


def test_parameter_file_round_trip_and_the_node_loads_it(tmp_path):
    err = VelocityError(bias=(0.01, 0.0, 0.0, 0.0, 0.0, 0.001), sigma=(0.08, 0.1, 0.01, 0.05, 0.03, 0.02))
    path = save_velocity_error(err, tmp_path / "ve.yaml", info={"windows": 5})
    got = load_velocity_error(path)
    np.testing.assert_allclose(got.bias, err.bias)
    np.testing.assert_allclose(got.sigma, err.sigma)
    node = LocalizationNode(config=LocalizationConfig(walk_error=got))
    np.testing.assert_allclose(node.models["walk"].error.sigma, err.sigma)
    # another section is kept on a rewrite of walk
    text = path.read_text() + "drive:\n  bias: {x: 0, y: 0, z: 0, roll: 0, pitch: 0, yaw: 0}\n" \
        "  sigma: {x: 0.3, y: 0.1, z: 0.01, roll: 0.01, pitch: 0.01, yaw: 0.05}\n"
    path.write_text(text)
    save_velocity_error(SIM_GAIT, path)
    assert load_velocity_error(path, "drive").sigma[0] == pytest.approx(0.3)
    assert load_velocity_error(path).sigma == pytest.approx(SIM_GAIT.sigma)


def test_the_robot_file_is_what_the_node_uses_by_default():
    # keizoku/robot/velocity_error.yaml, written by the tool: a real, non-trivial fit, under
    # Table 4.1's x, y and yaw sigmas (the simulated robot walks and turns as commanded far better
    # than real JAXON did)
    err = load_velocity_error()
    assert LocalizationConfig().walk_error == err
    assert 0.005 < err.sigma[0] < 0.075 and 0.005 < err.sigma[1] < 0.15 and 0.001 < err.sigma[5] < 0.15


def test_bad_parameter_files_are_one_line_errors(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("schema: keizoku.velocity_error/1\nwalk:\n  bias: {x: 1}\n")
    with pytest.raises(ValueError) as e:
        load_velocity_error(p)
    assert "bad.yaml" in str(e.value) and "\n" not in str(e.value)
    p.write_text("just: [text\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        load_velocity_error(p)
    with pytest.raises(ValueError, match="does not exist"):
        load_velocity_error(tmp_path / "missing.yaml")


def test_cli_prints_beside_table_4_1_and_writes_the_file(tmp_path, monkeypatch, capsys):
    """The command's plumbing (options, table, file, --dry-run). The simulated walk is replaced by
    a synthetic fit here (its maths are tested above; the walk costs a minute of CPU)."""
    from keizoku.benchmarks import localize
    from keizoku.cli import main

    fit = VelocityError(bias=(0.002, 0.0, 0.0, 0.0, 0.0, 0.0), sigma=(0.03, 0.09, 0.01, 0.05, 0.02, 0.02))
    trial = localize.IdentifyTrial(seed=0, errors=np.zeros((60, 6)), walking_seconds=70.0, sim_seconds=80.0,
                                   wall_seconds=1.0, fell=False)
    calls = []

    def fake(trials, loops, seed, scene, window, widen):
        calls.append((trials, loops, seed, scene, window, widen))
        return fit, [trial] * trials

    monkeypatch.setattr(localize, "identify_velocity_error_trials", fake)
    out = tmp_path / "ve.yaml"
    assert main(["identify", "velocity-error", "--dry-run", "--out", str(out), "--trials", "2"]) == 0
    text = capsys.readouterr().out
    assert "Table 4.1" in text and "dry run" in text and not out.exists()
    assert calls[-1] == (2, 1, 0, "flat", 1.0, 1.5)
    row = next(line for line in text.splitlines() if line.startswith("yaw "))
    assert "0.0200" in row and "0.150" in row  # the fit beside Table 4.1's gait yaw sigma
    assert main(["identify", "velocity-error", "--out", str(out), "--widen", "2"]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    assert load_velocity_error(out).sigma == pytest.approx(fit.sigma)
