"""Comparison reports: one Markdown file and one self-contained HTML page (plots embedded as
base64 PNG) with a table of every metric per run, statistics over Monte Carlo seeds, and
overlaid plots."""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

import numpy as np

from ..io.atomic import write_json_atomic, write_text_atomic
from . import plots
from .plots import group_of

# The median of a 3-dof chi-square: a consistent estimator's NEES median.
NEES_MEDIAN_3DOF = 2.366
# Table columns: (header, function of a metrics dict, which value is best: "min", "abs" (the
# smallest magnitude), ("log", target) / ("lin", target) (the closest to it), None (no best))
COLUMNS = [
    ("poses", lambda m: m["poses_matched"], None),
    ("path [m]", lambda m: m["path_length_m"], None),
    ("ATE rmse [m]", lambda m: m["ate"]["translation"]["rmse"], "min"),
    ("ATE mean [m]", lambda m: m["ate"]["translation"]["mean"], "min"),
    ("ATE median [m]", lambda m: m["ate"]["translation"]["median"], "min"),
    ("ATE max [m]", lambda m: m["ate"]["translation"]["max"], "min"),
    ("ATE % dist", lambda m: m["ate_pct_of_distance"], "min"),
    ("rot rmse [deg]", lambda m: m["ate"].get("rotation_deg", {}).get("rmse"), "min"),
    ("RPE mean [%]", lambda m: _mean([r["translation_pct"]["mean"] for r in m.get("rpe", [])]), "min"),
    ("RPE [deg/m]", lambda m: _mean([r["rotation_deg_per_m"]["mean"] for r in m.get("rpe", [])]), "min"),
    ("yaw drift [deg/m]", lambda m: m.get("yaw_drift_deg_per_m"), "abs"),
    ("tilt rmse [deg]", lambda m: m.get("tilt_error_deg", {}).get("rmse"), "min"),
    ("scale err [%]", lambda m: m.get("scale_error_pct"), "abs"),
    ("NEES pos (median)", lambda m: m.get("nees", {}).get("position", {}).get("median"), ("log", NEES_MEDIAN_3DOF)),
    ("NEES pos in 95% [%]", lambda m: _pct(m.get("nees", {}).get("position", {}).get("fraction_inside")), ("lin", 95.0)),
    ("NEES rot (median)", lambda m: m.get("nees", {}).get("orientation", {}).get("median"), ("log", NEES_MEDIAN_3DOF)),
    ("NEES rot in 95% [%]", lambda m: _pct(m.get("nees", {}).get("orientation", {}).get("fraction_inside")),
     ("lin", 95.0)),
]
BEST_NOTE = ("The best value of each column is in bold (the smallest error; for the NEES, the closest to "
             "a consistent estimator's: median 2.37, 95% inside).")


def _badness(v, rule) -> float | None:
    """How far a value is from the best by its column's rule (None: not ranked)."""
    if rule is None or v is None or not np.isfinite(v):
        return None
    if rule == "min":
        return float(v)
    if rule == "abs":
        return abs(float(v))
    kind, target = rule
    return abs(np.log(max(float(v), 1e-12) / target)) if kind == "log" else abs(float(v) - target)


def best_rows(values: list, rule) -> set[int]:
    """Indices of the best values of one column (ties included; none with fewer than two)."""
    bad = [_badness(v, rule) for v in values]
    ranked = [b for b in bad if b is not None]
    if len(ranked) < 2:
        return set()
    top = min(ranked)
    return {i for i, b in enumerate(bad) if b is not None and b <= top + 1e-12 * max(abs(top), 1e-300)}
NEES_NOTE = ("NEES: each estimate aligned on its first pose (position and yaw: the gauge its covariance "
             "has), the median over its poses and the share of poses inside the 95% bounds of a "
             "3-dof chi-square (0.22 to 9.35); a consistent estimator has a median near 2.4 and about "
             "95% inside, far above means over-confident, far below conservative.")
# Plot captions by file stem (the figures' names in words).
CAPTIONS = {"trajectory_top": "Trajectories seen from above, aligned to the ground truth",
            "errors": "Position and rotation errors over time",
            "rpe": "Relative pose errors by segment length",
            "nees": "NEES over time with its 95% bounds (first-pose gauge)"}
# Per-segment RPE error lists belong in plots, not in metrics.json.
METRICS_DROP = ("errors_m",)


def _pct(x):
    return None if x is None else 100.0 * x


def _mean(x):
    x = [v for v in x if v is not None and np.isfinite(v)]
    return float(np.mean(x)) if x else None


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if not np.isfinite(v):
        return "-"
    return f"{v:.4g}"


def seed_statistics(evals) -> list[tuple[str, int, dict]]:
    """(group, runs, {column: (mean, std, median)}) for groups with more than one run."""
    groups: dict[str, list] = {}
    for ev in evals:
        groups.setdefault(group_of(ev.name), []).append(ev.metrics)
    out = []
    for g, ms in groups.items():
        if len(ms) < 2:
            continue
        stats = {}
        for head, fn, _ in COLUMNS[2:]:
            vals = np.array([fn(m) for m in ms if fn(m) is not None], float)
            vals = vals[np.isfinite(vals)]
            stats[head] = (float(vals.mean()), float(vals.std()), float(np.median(vals))) if len(vals) else None
        out.append((g, len(ms), stats))
    return out


def markdown_table(evals) -> list[str]:
    """The metrics table (one row per evaluation, COLUMNS) as Markdown lines, each column's best
    value in bold."""
    values = [[fn(ev.metrics) for ev in evals] for _, fn, _ in COLUMNS]
    best = [best_rows(col, rule) for col, (_, _, rule) in zip(values, COLUMNS)]
    lines = ["| run | " + " | ".join(h for h, _, _ in COLUMNS) + " |",
             "|---|" + "---|" * len(COLUMNS)]
    for i, ev in enumerate(evals):
        cells = [f"**{_fmt(col[i])}**" if i in b else _fmt(col[i]) for col, b in zip(values, best)]
        lines.append(f"| {ev.name} | " + " | ".join(cells) + " |")
    return lines


def seed_table(stats) -> list[str]:
    """The Monte Carlo summary (seed_statistics) as Markdown lines, each column's best mean in bold."""
    heads = [(h, rule) for h, _, rule in COLUMNS[2:]]
    means = [[None if st[h] is None else st[h][0] for _, _, st in stats] for h, _ in heads]
    best = [best_rows(col, rule) for col, (_, rule) in zip(means, heads)]
    lines = ["## Over Monte Carlo seeds (mean / std / median)", "",
             "| group | runs | " + " | ".join(h for h, _ in heads) + " |",
             "|---|---|" + "---|" * len(heads)]
    for i, (g, n, st) in enumerate(stats):
        cells = []
        for (h, _), b in zip(heads, best):
            v = st[h]
            text = "-" if v is None else f"{v[0]:.4g} / {v[1]:.2g} / {v[2]:.4g}"
            cells.append(f"**{text}**" if i in b else text)
        lines.append(f"| {g} | {n} | " + " | ".join(cells) + " |")
    return lines + [""]


def write_report(evals, out_dir: Path, title: str = "vigraph comparison", gt_name: str = "",
                 runs: list | None = None, loops: dict | None = None) -> tuple[Path, Path]:
    """report.md and report.html (+ the PNGs and metrics.json) in out_dir. ``runs``: for each
    evaluation (run directory or None, its whole ground truth or None): the initialisation
    errors and the run time of each stage are reported for those with a run directory.
    ``loops``: the accepted loops drawn on the top view (plots.trajectory_top)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    pngs = plots.all_plots(evals, out_dir, loops=loops)
    write_json_atomic(out_dir / "metrics.json", {ev.name: ev.metrics for ev in evals}, drop=METRICS_DROP)
    align = evals[0].alignment.method
    md = [f"# {title}", "", f"Ground truth: `{gt_name}`; alignment: {align} on "
          f"{evals[0].metrics['aligned_on']} poses; RPE over "
          + ", ".join(f"{r['length_m']:.1f}" for r in evals[0].metrics.get("rpe", [])) + " m.", ""]
    stats = seed_statistics(evals)
    if stats:  # the summary over seeds first: what a reader of a Monte Carlo batch wants
        md += seed_table(stats)
        md += ["## Every run", ""]
    md += markdown_table(evals) + ["", BEST_NOTE, ""]
    if any("nees" in ev.metrics for ev in evals):
        md += [NEES_NOTE, ""]
    md += run_tables(evals, runs or [])
    md += [f"![{CAPTIONS.get(p.stem, p.stem)}]({p.name})" for p in pngs]
    md_path = out_dir / "report.md"
    write_text_atomic(md_path, "\n".join(md) + "\n")
    html_path = out_dir / "report.html"
    write_text_atomic(html_path, _html(title, md, pngs))
    return md_path, html_path


def _cell(tag: str, text: str) -> str:
    """A table cell; a Markdown **best** value bold."""
    if text.startswith("**") and text.endswith("**") and len(text) > 4:
        return f"<{tag} class='best'><b>{html.escape(text[2:-2])}</b></{tag}>"
    return f"<{tag}>{html.escape(text)}</{tag}>"


def _code_spans(text: str) -> str:
    """Markdown `code` spans as HTML <code> (no literal backticks on the page)."""
    return re.sub(r"`([^`]*)`", r"<code>\1</code>", text)


def run_tables(evals, runs: list) -> list[str]:
    """Markdown tables of the runs' initialisation errors against their ground truth (from
    init.json) and of the run time of each stage (summary.json); ``runs``: (run directory or
    None, ground truth or None) per evaluation."""
    import json
    from .init_metrics import init_metrics
    init_rows, time_rows = [], []
    for ev, (run, gt) in zip(evals, runs):
        if run is None or not Path(run).is_dir():
            continue
        run = Path(run)
        if (run / "summary.json").exists():
            summ = json.loads((run / "summary.json").read_text())
            time_rows.append((ev.name, {**summ.get("wall_time_s", {}), "total": summ.get("pipeline_s")}))
        if gt is not None and gt.R_W_B is not None and (run / "init.json").exists():
            j = json.loads((run / "init.json").read_text())
            if j.get("status") != "ok":
                init_rows.append(f"| {ev.name} | {j.get('status')} | - | - | - | - | - | - |")
                continue
            row = {"status": "ok", "t0_ns": int(j["window"]["t0_ns"])}
            for name, key in (("g", "g_B0"), ("v", "v_B0"), ("ba", "b_a"), ("bg", "b_g")):
                row.update({f"{name}{c}": float(x) for c, x in zip("xyz", j[key])})
            m = init_metrics([row], gt)
            med = [m[k]["median"] if m[k] else None for k in ("velocity_error_mps", "velocity_error_pct_of_speed",
                                                              "gravity_direction_error_deg", "accel_bias_error",
                                                              "gyro_bias_error")]
            init_rows.append(f"| {ev.name} | ok ({j.get('branch', '')}) | {_fmt(j['window'].get('duration_s'))} | "
                             + " | ".join(_fmt(v) for v in med) + " |")
    out = []
    if init_rows:
        out += ["## Initialisation against the ground truth", "",
                "| run | status | window [s] | velocity error [m/s] | velocity error [% of speed] | "
                "gravity direction error [deg] | accel bias error [m/s^2] | gyro bias error [rad/s] |",
                "|---|---|---|---|---|---|---|---|", *init_rows, ""]
    if time_rows:
        stages = [(k, name) for k, name in STAGES if k not in OPTIONAL_STAGES or any(k in w for _, w in time_rows)]
        out += ["## Run time of each stage [s]", "",
                "| run | " + " | ".join(name for _, name in stages) + " | total |",
                "|---|" + "---|" * (len(stages) + 1)]
        for name, w in time_rows:
            cells = [w.get(k) for k, _ in stages]
            # the whole run's (summary.json pipeline_s: also the outputs and checks no stage holds),
            # as the run's success line says; the stages' sum for a run folder without it
            total = w.get("total") if w.get("total") is not None else sum(c for c in cells if c is not None)
            out.append(f"| {name} | " + " | ".join(_fmt(c) for c in cells + [total]) + " |")
        out.append("")
    return out


# summary.json's wall_time_s keys in the report's stage table (the loops' and the Rerun
# recording's only when a run has them: loops.enabled, vigraph run --viz)
STAGES = (("load_s", "loading and tracking"), ("init_s", "initialisation"), ("offset_refinement_s", "offset refinement"),
          ("backend_s", "back-end"), ("loops_s", "loop closure"), ("viz_s", "Rerun recording"))
# columns only when a run has them
OPTIONAL_STAGES = ("loops_s", "viz_s")


def _html(title, md_lines, pngs) -> str:
    body = []
    table = []
    for line in md_lines:
        if line.startswith("|"):
            if set(line.replace("|", "").strip()) <= set("-"):
                continue
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            tag = "th" if not table else "td"
            table.append("<tr>" + "".join(_cell(tag, c) for c in cells) + "</tr>")
            continue
        if table:
            body.append("<table>" + "".join(table) + "</table>")
            table = []
        if line.startswith("# "):
            body.append(f"<h1>{html.escape(line[2:])}</h1>")
        elif line.startswith("## "):
            body.append(f"<h2>{html.escape(line[3:])}</h2>")
        elif line.startswith("!["):
            continue
        elif line.strip():
            body.append(f"<p>{_code_spans(html.escape(line))}</p>")
    if table:
        body.append("<table>" + "".join(table) + "</table>")
    for p in pngs:
        data = base64.b64encode(p.read_bytes()).decode()
        cap = html.escape(CAPTIONS.get(p.stem, p.stem))
        body.append(f'<figure><img src="data:image/png;base64,{data}" alt="{cap}"><figcaption>{cap}</figcaption></figure>')
    style = ("body{font-family:sans-serif;margin:2em;max-width:1400px}table{border-collapse:collapse;"
             "font-size:12px}td,th{border:1px solid #ccc;padding:3px 6px;text-align:right}"
             "th{background:#eee}td.best{background:#e3f4e3}img{max-width:100%}")
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>" + "\n".join(body) + "</body></html>\n")
