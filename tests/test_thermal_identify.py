"""``keizoku identify thermal`` and the identification on the sim plant (keizoku.benchmarks.thermal).

The tool runs heating and cooling runs on the simulator's three-part motor plant, fits the
estimator's parameters per joint class (thesis Eqs. 3.5-3.10, extended), and writes them to a
parameter file that the estimator then loads. Tests use a tmp copy of the robot's file and a few
classes (each class is one plant axis: cheap).
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from keizoku.benchmarks.thermal import identify_on_plant
from keizoku.cli import main
from keizoku.sim.thermal_plant import COPPER_ALPHA_PER_K, ThermalPlant
from keizoku.world_model import thermal as th


@pytest.fixture
def prior(tmp_path):
    path = tmp_path / "thermal_params.yaml"
    path.write_text(th.PARAMS_PATH.read_text())
    return path


def _err_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    return err


def test_cli_writes_a_file_the_estimator_loads(prior, tmp_path, capsys):
    out = tmp_path / "identified" / "thermal.yaml"
    before = th.read_thermal_file(prior)
    rc = main(["identify", "thermal", "--params", str(prior), "--out", str(out), "--classes", "knee,small",
               "--json"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report["model"] == "corrected" and set(report["classes"]) == {"knee", "small"}
    assert th.read_thermal_file(prior) == before  # --out: the input file is untouched
    doc = th.read_thermal_file(out)
    assert doc["defaults"] == before["defaults"]
    for cls in before["classes"]:
        if cls not in ("knee", "small"):
            assert doc["classes"][cls] == before["classes"][cls]
    assert "identified on the sim plant" in doc["classes"]["knee"]["source"]
    assert sorted(os.listdir(out.parent)) == ["thermal.yaml"]  # atomic: no temp file left
    # The estimator loads it, and it is the fit that was printed (5 significant digits).
    p = th.load_thermal_params(out)
    knee, elbow = p.index("right_knee"), p.index("left_elbow")
    fk = report["classes"]["knee"]
    assert p.k_h[knee] == pytest.approx(fk["k_h"], rel=1e-4) and p.k_c[knee] == pytest.approx(fk["k_c"], rel=1e-4)
    assert p.winding_lag_s[knee] > 0 and p.alpha[elbow] > 0 and p.corrected
    assert p.k_h[p.index("left_hip_roll")] == before["classes"]["hip_roll"]["k_h"]
    est = th.ThermalEstimator(p)
    est.update(np.full(33, 100.0), 1.0)
    assert np.all(np.isfinite(est.torque_limits()))
    # The table form, and --dry-run writes nothing.
    mtime = out.stat().st_mtime_ns
    assert main(["identify", "thermal", "--params", str(out), "--classes", "knee", "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "knee" in text and "K_h" in text and "1/K_c" in text and "rise" in text and "nothing written" in text
    assert out.stat().st_mtime_ns == mtime


def test_cli_thesis_model_writes_zero_corrections(prior, capsys):
    th.write_identified(prior, "knee", 9e-6, 7e-3, alpha=0.004, winding_ratio=0.3, winding_lag_s=3.0)
    assert main(["identify", "thermal", "--params", str(prior), "--classes", "knee", "--thesis-model"]) == 0
    assert "thesis model" in capsys.readouterr().out
    p = th.load_thermal_params(prior, ["left_knee"])
    assert (p.alpha[0], p.winding_ratio[0], p.winding_lag_s[0]) == (0.0, 0.0, 0.0)  # no stale corrections
    # The thesis model's k_h is the plant's heating at the run's temperature: above its ambient value.
    plant_kh, plant_kc = ThermalPlant(["left_knee"]).effective_lumped_params(T_ref_c=25.0)
    assert p.k_h[0] > 1.1 * plant_kh[0] and p.k_c[0] == pytest.approx(plant_kc[0], rel=0.03)


@pytest.mark.parametrize("content", [None, "classes: [1, 2\n", "schema: other/9\nclasses: {}\n",
                                     "classes: {knee: {k_h: -1.0, k_c: 5.0e-3}}\n", "\x00\x01 binary"])
def test_cli_bad_parameter_file_is_one_line(tmp_path, capsys, content):
    path = tmp_path / "p.yaml"
    if content is not None:
        path.write_text(content)
    assert main(["identify", "thermal", "--params", str(path), "--dry-run"]) == 2
    err = _err_line(capsys)
    assert err.startswith("keizoku: error: ") and "p.yaml" in err
    # The estimator side says the same in one line.
    with pytest.raises(ValueError) as exc:
        th.load_thermal_params(path)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("argv, words", [
    (["--classes", "tail"], "unknown joint class"),
    (["--load-fraction", "0"], "load fraction"),
    (["--low-fraction", "0.9"], "low fraction"),
    (["--noise", "-1"], "noise"),
    (["--load-fraction", "1.2", "--classes", "small"], "tripped"),
])
def test_cli_bad_arguments_are_one_line(prior, capsys, argv, words):
    before = prior.read_text()
    assert main(["identify", "thermal", "--params", str(prior), *argv]) == 2
    assert words in _err_line(capsys)
    assert prior.read_text() == before


def test_identification_on_the_plant_finds_its_physics():
    """The corrected fit, from the housing sensor alone, finds the plant's copper coefficient, its
    slow time constant, its heating at ambient, and (roughly) its winding lag and winding share."""
    prior = th.load_thermal_params()
    fits = identify_on_plant(prior, classes=["knee", "small"], seed=2)
    plant = ThermalPlant([fits["knee"]["joint"], fits["small"]["joint"]])
    k_h, k_c = plant.effective_lumped_params(T_ref_c=25.0)
    a11, a12, a21, a22 = plant._A
    fast = -(a11 + a22) / 2 + np.sqrt((a11 + a22) ** 2 / 4 - (a11 * a22 - a12 * a21))  # fast mode [1/s]
    for j, cls in enumerate(("knee", "small")):
        f = fits[cls]
        assert f["k_c"] == pytest.approx(k_c[j], rel=0.01)
        assert f["k_h"] == pytest.approx(k_h[j], rel=0.02)
        assert f["alpha_per_k"] == pytest.approx(COPPER_ALPHA_PER_K / (1 + 5 * COPPER_ALPHA_PER_K), rel=0.06)
        assert f["winding_lag_s"] == pytest.approx(1.0 / fast[j], rel=0.25)
        assert f["winding_ratio"] == pytest.approx(plant.r_wh[j] / plant.r_ha[j], rel=0.25)
        assert f["time_constant_s"] == pytest.approx(1.0 / f["k_c"])
