"""``keizoku report [--out DIR]``: the benchmark and thesis-experiment results as one page.

Reads ``benchmarks/results/thesis.json`` (``keizoku eval thesis``) and
``benchmarks/results/latest.json`` (``keizoku bench all``) and writes ``DIR/index.html`` (plots
embedded, each next to the thesis's figure) and ``DIR/report.md`` (the same tables). An
experiment that was not run, or whose capability is missing, is shown as such with its reason.
"""

from __future__ import annotations

import argparse
import base64
import html
import io
import json
import math
from pathlib import Path
from typing import Any

DEFAULT_OUT = Path("benchmarks/report")


def _load(path: Path) -> dict[str, Any] | None:
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON ({exc.msg} at line {exc.lineno})") from None


def _f(v: Any, nd: int = 3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return "n/a" if not math.isfinite(v) else f"{v:.{nd}g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


def _ok(batch: dict[str, Any]) -> list[dict[str, Any]]:
    return [t for t in batch.get("per_trial", []) if t.get("success")]


# --------------------------------------------------------------------------------------------
# tables: (header, rows) per experiment
# --------------------------------------------------------------------------------------------
def _table_localization(entry: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    head = ["source", "mean |x| m", "mean |y| m", "mean |yaw| rad", "final x m", "final y m", "final yaw rad"]
    rows = []
    for batch in entry["batches"].values():
        for t in batch.get("per_trial", []):
            for src, s in (t.get("sources") or {}).items():
                if s is None:
                    rows.append([f"{src} (seed {t['seed']})"] + ["not measured"] * 6)
                    continue
                m, f = s["mean_abs"], s["final"]
                rows.append([f"{src} (seed {t['seed']})", _f(m["x"]), _f(m["y"]), _f(m["yaw"]),
                             _f(f["x"]), _f(f["y"]), _f(f["yaw"])])
    return head, rows


def _table_missions(entry: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    head = ["batch", "successes", "stop time mean s", "time mean s (successes)",
            "valve stance xy m", "valve stance yaw deg", "failure reasons"]
    rows = []
    for label, b in entry["batches"].items():
        if "error" in b:
            rows.append([label, "not run", "", "", "", "", b["error"]])
            continue
        vs = b.get("valve_stance_error_mean") or {}
        reasons = sorted({t.get("reason", "") for t in b.get("per_trial", []) if not t.get("success")})
        rows.append([label, f"{b.get('successes')}/{b.get('trials')}", _f(b.get("stop_time_s_mean")),
                     _f(b.get("time_s_mean_successes")), _f(vs.get("xy_m")), _f(vs.get("yaw_deg")),
                     "; ".join(r for r in reasons if r)[:300]])
    return head, rows


def _table_flat(entry: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    head = ["batch", "seed", "figures"]
    rows = []
    for label, b in entry["batches"].items():
        if "error" in b:
            rows.append([label, "", f"not run: {b['error']}"])
            continue
        for t in b.get("per_trial", []):
            if not t.get("success") and t.get("reason"):
                rows.append([label, str(t["seed"]), f"failed: {t['reason']}"])
                continue
            figs = ", ".join(f"{k} = {_f(v)}" for k, v in t.items()
                             if k not in ("seed", "success", "reason", "wall_time_s", "series", "options")
                             and not isinstance(v, (list, dict)))
            nested = {k: v for k, v in t.items() if isinstance(v, dict) and k != "options"}
            for k, v in nested.items():
                figs += f"; {k}: " + ", ".join(f"{kk} = {_f(vv)}" for kk, vv in v.items()
                                               if not isinstance(vv, (list, dict)))
            rows.append([label, str(t["seed"]), figs])
    return head, rows


def _table_thermal_limit(entry: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    head = ["seed", "run", "hottest joint", "peak torque N m", "held torque N m", "peak winding C", "T_max C",
            "peak estimate C", "fell", "box held"]
    rows = []
    for b in entry["batches"].values():
        for t in b.get("per_trial", []):
            for run in ("with_limiter", "without_limiter"):
                r = t.get(run)
                if isinstance(r, dict):
                    rows.append([str(t["seed"]), run.replace("_", " "), str(r.get("hottest_joint")),
                                 _f(r.get("peak_torque_nm")), _f(r.get("held_torque_nm")),
                                 _f(r.get("peak_winding_c")), _f(r.get("T_max_c")), _f(r.get("peak_estimate_c")),
                                 str(r.get("fell")), str(r.get("box_held"))])
    return head, rows


def _table_thermal_estimate(entry: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    head = ["seed", "model", "max abs error C (housing)", "worst joint", "thesis model max abs error C",
            "winding max abs error C", "peak housing C", "trips"]
    rows = []
    for b in entry["batches"].values():
        for t in b.get("per_trial", []):
            rows.append([str(t["seed"]), str(t.get("model", "")), _f(t.get("max_abs_error_c")),
                         str(t.get("worst_joint")), _f(t.get("thesis_model_max_abs_error_c")),
                         _f(t.get("max_abs_error_winding_c")), _f(t.get("peak_housing_c")), _f(t.get("tripped"))])
    return head, rows


def _table_recognition(entry: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    head = ["seed", "pose", "detections", "mu x m", "mu y m", "mu z m", "sigma x m", "sigma y m", "sigma z m",
            "sigma pitch rad", "sigma yaw rad"]
    rows = []
    for b in entry["batches"].values():
        for t in b.get("per_trial", []):
            for pose in ("fused", "gait"):
                r = t.get(pose)
                if not isinstance(r, dict):
                    continue
                mu, sd = r.get("mean", {}), r.get("std", {})
                rows.append([str(t["seed"]), pose, str(r.get("walking_detections")), _f(mu.get("x")), _f(mu.get("y")),
                             _f(mu.get("z")), _f(sd.get("x")), _f(sd.get("y")), _f(sd.get("z")), _f(sd.get("pitch")),
                             _f(sd.get("yaw"))])
    return head, rows


TABLES = {"localization": _table_localization, "valve_stance": _table_missions, "stop_time": _table_missions,
          "thermal_limit": _table_thermal_limit, "thermal_estimate": _table_thermal_estimate,
          "recognition": _table_recognition}


# --------------------------------------------------------------------------------------------
# plots (matplotlib, embedded as PNG)
# --------------------------------------------------------------------------------------------
def _figure_png(draw) -> str | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(7.5, 3.4), dpi=100)
    try:
        if not draw(fig):
            return None
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
        return base64.b64encode(buf.getvalue()).decode()
    finally:
        plt.close(fig)


def _plot_localization(entry: dict[str, Any]) -> str | None:
    def draw(fig) -> bool:
        trials = [t for b in entry["batches"].values() for t in b.get("per_trial", []) if t.get("series")]
        if not trials:
            return False
        s = trials[0]["series"]
        axes = fig.subplots(1, 2)
        for src in ("gait", "vo", "pf", "pf_slam"):
            if src in s and s[src]:
                e = s[src]
                n = min(len(s["t"]), len(e))
                axes[0].plot(s["t"][:n], [math.hypot(r[0], r[1]) for r in e[:n]], label=src)
                axes[1].plot(s["t"][:n], [abs(r[2]) for r in e[:n]], label=src)
        axes[0].set(xlabel="time [s]", ylabel="position error [m]", title="xy error over time")
        axes[1].set(xlabel="time [s]", ylabel="|yaw error| [rad]", title="yaw error over time")
        axes[0].legend(fontsize=7)
        return True
    return _figure_png(draw)


def _plot_bars(entry: dict[str, Any], key: str, ylabel: str, title: str) -> str | None:
    def draw(fig) -> bool:
        labels, values = [], []
        for label, b in entry["batches"].items():
            v = b.get(key)
            if isinstance(v, (int, float)) and math.isfinite(v):
                labels.append(label)
                values.append(v)
        if not values:
            return False
        ax = fig.subplots()
        ax.bar(labels, values, color="#4a7fb5")
        ax.set(ylabel=ylabel, title=title)
        ax.tick_params(axis="x", labelsize=7)
        return True
    return _figure_png(draw)


def _plot_success(entry: dict[str, Any]) -> str | None:
    def draw(fig) -> bool:
        labels, rates = [], []
        for label, b in entry["batches"].items():
            if b.get("trials"):
                labels.append(label)
                rates.append(b["successes"] / b["trials"])
        if not rates:
            return False
        ax = fig.subplots()
        ax.bar(labels, rates, color="#5a9e6f")
        ax.set(ylim=(0, 1), ylabel="success rate", title="success per batch")
        return True
    return _figure_png(draw)


def _plot_series(entry: dict[str, Any]) -> str | None:
    """Any trial series of the form {"t": [...], name: [...]} (thermal runs: temperature, limit)."""
    def draw(fig) -> bool:
        series = [(label, t["series"]) for label, b in entry["batches"].items()
                  for t in b.get("per_trial", []) if isinstance(t.get("series"), dict) and "t" in t["series"]]
        if not series:
            return False
        ax = fig.subplots()
        for label, s in series[:1]:
            for name, v in s.items():
                if name != "t" and isinstance(v, list) and v and isinstance(v[0], (int, float)):
                    ax.plot(s["t"][:len(v)], v, label=name)
        ax.set(xlabel="time [s]", title="over time")
        ax.legend(fontsize=7)
        return True
    return _figure_png(draw)


def plots_for(key: str, entry: dict[str, Any]) -> list[str]:
    if key == "localization":
        pngs = [_plot_localization(entry)]
    elif key == "stop_time":
        pngs = [_plot_bars(entry, "stop_time_s_mean", "stop time [s]", "mean stop time per batch")]
    elif key == "valve_stance":
        pngs = [_plot_success(entry)]
    else:
        pngs = [_plot_series(entry)]
    return [p for p in pngs if p]


# --------------------------------------------------------------------------------------------
# the page
# --------------------------------------------------------------------------------------------
def _md_table(head: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(c.replace("|", "/") for c in r) + " |" for r in rows]
    return "\n".join(out)


def _html_table(head: list[str], rows: list[list[str]]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def build_report(thesis: dict[str, Any] | None, bench: dict[str, Any] | None) -> tuple[str, str]:
    """(html, markdown) of the report."""
    from keizoku.benchmarks.thesis import EXPERIMENTS, missing_reason

    md = ["# keizoku evaluation report", ""]
    body = ["<h1>keizoku evaluation report</h1>"]
    if thesis is None:
        md.append("No thesis experiments have been run (`keizoku eval thesis`).")
        body.append("<p>No thesis experiments have been run (<code>keizoku eval thesis</code>).</p>")
    else:
        md.append(f"Thesis experiments run {thesis.get('time')}{' (quick)' if thesis.get('quick') else ''}.")
        body.append(f"<p>Thesis experiments run {html.escape(str(thesis.get('time')))}"
                    f"{' (quick)' if thesis.get('quick') else ''}.</p>")
    entries = (thesis or {}).get("experiments", {})
    for n, exp in enumerate(EXPERIMENTS, 1):
        md += ["", f"## {n}. {exp.title}", "", f"Thesis: {exp.thesis}", ""]
        body += [f"<h2>{n}. {html.escape(exp.title)}</h2>", f"<p class=thesis>Thesis: {html.escape(exp.thesis)}</p>"]
        entry = entries.get(exp.key)
        if entry is None:
            md.append("**Not run.**")
            body.append("<p class=missing>Not run.</p>")
            continue
        missing = {label: r for label, b in entry["batches"].items() if (r := missing_reason(b))}
        for label, reason in missing.items():
            md.append(f"- {label}: **not measured** ({reason})")
            body.append(f"<p class=missing>{html.escape(label)}: not measured ({html.escape(reason)})</p>")
        head, rows = TABLES.get(exp.key, _table_flat)(entry)
        if rows:
            md.append(_md_table(head, rows))
            body.append(_html_table(head, rows))
        for png in plots_for(exp.key, entry):
            body.append(f'<img alt="{html.escape(exp.key)}" src="data:image/png;base64,{png}">')
    md += ["", "## Benchmarks (`keizoku bench all`)", ""]
    body.append("<h2>Benchmarks (<code>keizoku bench all</code>)</h2>")
    if bench is None:
        md.append("Not run.")
        body.append("<p class=missing>Not run.</p>")
    else:
        rows = []
        for name, out in bench.get("benchmarks", {}).items():
            figs = out.get("error") and f"not measured: {out['error']}" or ", ".join(
                f"{k} = {_f(v)}" for k, v in out.items() if not isinstance(v, (dict, list)))
            rows.append([name, figs])
        rows += [[f"ratio: {k}", _f(v)] for k, v in bench.get("ratios", {}).items()]
        md.append(_md_table(["benchmark", "figures"], rows))
        body.append(_html_table(["benchmark", "figures"], rows))
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.4}"
             "table{border-collapse:collapse;font-size:12px;margin:0.5em 0}"
             "td,th{border:1px solid #bbb;padding:3px 6px;vertical-align:top}"
             ".thesis{color:#555}.missing{color:#a33}img{display:block;margin:0.5em 0}")
    page = (f"<!doctype html><html><head><meta charset=utf-8><title>keizoku report</title>"
            f"<style>{style}</style></head><body>{''.join(body)}</body></html>\n")
    return page, "\n".join(md) + "\n"


def write_report(out: str | Path = DEFAULT_OUT, thesis_path: str | Path = "benchmarks/results/thesis.json",
                 bench_path: str | Path = "benchmarks/results/latest.json") -> list[Path]:
    page, md = build_report(_load(Path(thesis_path)), _load(Path(bench_path)))
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    (d / "index.html").write_text(page)
    (d / "report.md").write_text(md)
    return [d / "index.html", d / "report.md"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="directory for index.html and report.md")
    parser.add_argument("--thesis", default="benchmarks/results/thesis.json", help="keizoku eval thesis results")
    parser.add_argument("--bench", default="benchmarks/results/latest.json", help="keizoku bench all results")


def run(args: argparse.Namespace) -> int:
    paths = write_report(args.out, args.thesis, args.bench)
    print(f"report: {paths[0]} and {paths[1]}")
    return 0
