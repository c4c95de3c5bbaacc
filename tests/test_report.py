"""``keizoku report``: the thesis experiments' results as one page, missing capabilities marked."""

import json
import subprocess
import sys

from keizoku.benchmarks.evaluation import evaluate
from keizoku.benchmarks.report import build_report, write_report


def test_report_shows_measured_batches_and_marks_missing_ones(tmp_path):
    stand = evaluate("stand", seeds=1, options={"seconds": 0.5}, workers=1, results=tmp_path / "s.jsonl")
    thesis = {"time": "now", "quick": True, "experiments": {
        "stop_time": {"title": "t", "thesis": "x", "batches": {
            "stand": stand,
            "door_valve during": {"error": "experiment 'mission' cannot be loaded: no door_valve"},
            "door_valve stop": {"trials": 2, "successes": 0, "stop_time_s_mean": 3.0, "per_trial": [
                {"seed": 0, "success": False, "reason": "skill open_door is not installed"},
                {"seed": 1, "success": False, "reason": "skill open_door is not installed"}]}}},
    }}
    page, md = build_report(thesis, None)
    assert "| stand | 1/1 |" in md  # the measured batch is in the table
    assert "door_valve during: **not measured** (experiment 'mission' cannot be loaded" in md
    assert "door_valve stop: **not measured** (skill open_door is not installed)" in md
    assert "## 1. Localization" in md and "**Not run.**" in md  # never run: said so, not faked
    assert "<img" in page  # the stop-time bars
    (tmp_path / "thesis.json").write_text(json.dumps(thesis))
    paths = write_report(tmp_path / "out", tmp_path / "thesis.json", tmp_path / "none.json")
    assert all(p.exists() and p.stat().st_size > 0 for p in paths)


def test_a_corrupt_results_file_is_a_one_line_error(tmp_path):
    bad = tmp_path / "thesis.json"
    bad.write_text("{not json")
    r = subprocess.run([sys.executable, "-m", "keizoku.cli", "report", "--thesis", str(bad), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.startswith("keizoku: error: ") and "not valid JSON" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
