"""``keizoku eval``: trials in parallel processes or on Ray, failures recorded, resume skips done trials."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from keizoku.benchmarks.evaluation import EvalError, evaluate

PLUGINS = Path(__file__).parent / "plugins"


@pytest.fixture
def plugins_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(PLUGINS))


def test_stand_trials_in_worker_processes(tmp_path):
    out = evaluate("stand", seeds=2, options={"seconds": 1.0}, workers=2, results=tmp_path / "r.jsonl")
    assert out["trials"] == 2 and out["successes"] == 2
    assert [r["seed"] for r in out["per_trial"]] == [0, 1]
    assert all(r["pelvis_tilt_deg"] < 5.0 for r in out["per_trial"])
    lines = (tmp_path / "r.jsonl").read_text().splitlines()
    assert len(lines) == 2 and all(json.loads(x)["options"] == {"seconds": 1.0} for x in lines)


def test_a_raising_and_a_dying_trial_are_recorded_not_dropped(tmp_path, plugins_on_path):
    out = evaluate("eval_fixtures:FLAKY", seeds=3, workers=2, results=tmp_path / "r.jsonl")
    by_seed = {r["seed"]: r for r in out["per_trial"]}
    assert out["trials"] == 3 and out["successes"] == 1
    assert by_seed[0]["success"] and by_seed[0]["value"] == 0
    assert "trial raised on purpose" in by_seed[1]["reason"]
    assert by_seed[2]["reason"].startswith("crashed") and "exit status 3" in by_seed[2]["reason"]


def test_resume_skips_the_trials_already_done(tmp_path, plugins_on_path):
    results = tmp_path / "r.jsonl"
    evaluate("eval_fixtures:FLAKY", seeds=[0], workers=1, results=results)
    with results.open("a") as f:
        f.write('{"seed": 9, "succ')  # a line cut by an interruption is ignored
    out = evaluate("eval_fixtures:FLAKY", seeds=[0, 3], workers=1, results=results, resume=True)
    assert out["skipped_done"] == 1 and out["trials"] == 2 and out["successes"] == 2


def test_bad_experiments_are_one_line_errors():
    with pytest.raises(EvalError, match="unknown experiment 'nope'"):
        evaluate("nope")
    with pytest.raises(EvalError, match="needs a NAME"):
        evaluate("mission")
    r = subprocess.run([sys.executable, "-m", "keizoku.cli", "eval", "stand", "--seeds", "0"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip() == "keizoku: error: --seeds must be > 0"


@pytest.mark.slow
def test_the_same_trials_on_a_local_ray_cluster(tmp_path, plugins_on_path):
    pytest.importorskip("ray")
    out = evaluate("eval_fixtures:FLAKY", seeds=[0, 1, 3], workers=1, ray_address="local",
                   results=tmp_path / "r.jsonl")
    by_seed = {r["seed"]: r for r in out["per_trial"]}
    assert out["executor"] == "ray:local" and out["trials"] == 3
    assert by_seed[0]["success"] and by_seed[3]["value"] == 30
    assert "trial raised on purpose" in by_seed[1]["reason"]


def test_bench_all_writes_latest_and_marks_what_is_not_measured(tmp_path, monkeypatch):
    import keizoku.benchmarks as B
    from keizoku.benchmarks.suite import bench_all

    monkeypatch.setitem(B.BENCHMARKS, "missing", "keizoku.benchmarks.nothing_here:bench")
    out = bench_all(["executive", "missing"], out_dir=tmp_path, timeout_s=600)
    latest = json.loads((tmp_path / "latest.json").read_text())
    assert latest["benchmarks"]["executive"]["overhead_ratio"] > 0
    assert "error" in out["benchmarks"]["missing"]
    assert "executive_vs_bare_py_trees" in latest["ratios"]
    assert "not measured" in (tmp_path / "latest.md").read_text()
