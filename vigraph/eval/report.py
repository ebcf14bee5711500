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

# Table columns: (header, function of a metrics dict)
COLUMNS = [
    ("poses", lambda m: m["poses_matched"]),
    ("path [m]", lambda m: m["path_length_m"]),
    ("ATE rmse [m]", lambda m: m["ate"]["translation"]["rmse"]),
    ("ATE mean [m]", lambda m: m["ate"]["translation"]["mean"]),
    ("ATE median [m]", lambda m: m["ate"]["translation"]["median"]),
    ("ATE max [m]", lambda m: m["ate"]["translation"]["max"]),
    ("ATE % dist", lambda m: m["ate_pct_of_distance"]),
    ("rot rmse [deg]", lambda m: m["ate"].get("rotation_deg", {}).get("rmse")),
    ("RPE mean [%]", lambda m: _mean([r["translation_pct"]["mean"] for r in m.get("rpe", [])])),
    ("RPE [deg/m]", lambda m: _mean([r["rotation_deg_per_m"]["mean"] for r in m.get("rpe", [])])),
    ("yaw drift [deg/m]", lambda m: m.get("yaw_drift_deg_per_m")),
    ("tilt rmse [deg]", lambda m: m.get("tilt_error_deg", {}).get("rmse")),
    ("scale err [%]", lambda m: m.get("scale_error_pct")),
    ("NEES pos", lambda m: m.get("nees", {}).get("position", {}).get("mean")),
    ("NEES rot", lambda m: m.get("nees", {}).get("orientation", {}).get("mean")),
]
# Per-segment RPE error lists belong in plots, not in metrics.json.
METRICS_DROP = ("errors_m",)
SEED_RE = re.compile(r"^(.*?)[_-]?seed[_-]?\d+$")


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


def group_of(name: str) -> str:
    """Runs named <label>_seed<N> are Monte Carlo repetitions of <label>."""
    m = SEED_RE.match(name)
    return m.group(1) if m else name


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
        for head, fn in COLUMNS[2:]:
            vals = np.array([fn(m) for m in ms if fn(m) is not None], float)
            vals = vals[np.isfinite(vals)]
            stats[head] = (float(vals.mean()), float(vals.std()), float(np.median(vals))) if len(vals) else None
        out.append((g, len(ms), stats))
    return out


def markdown_table(evals) -> list[str]:
    """The metrics table (one row per evaluation, COLUMNS) as Markdown lines."""
    lines = ["| run | " + " | ".join(h for h, _ in COLUMNS) + " |",
             "|---|" + "---|" * len(COLUMNS)]
    for ev in evals:
        lines.append(f"| {ev.name} | " + " | ".join(_fmt(fn(ev.metrics)) for _, fn in COLUMNS) + " |")
    return lines


def write_report(evals, out_dir: Path, title: str = "vigraph comparison", gt_name: str = "") -> tuple[Path, Path]:
    """report.md and report.html (+ the PNGs and metrics.json) in out_dir."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    pngs = plots.all_plots(evals, out_dir)
    write_json_atomic(out_dir / "metrics.json", {ev.name: ev.metrics for ev in evals}, drop=METRICS_DROP)
    align = evals[0].alignment.method
    md = [f"# {title}", "", f"Ground truth: `{gt_name}`; alignment: {align} on "
          f"{evals[0].metrics['aligned_on']} poses; RPE over "
          + ", ".join(f"{r['length_m']:.1f}" for r in evals[0].metrics.get("rpe", [])) + " m.", ""]
    md += markdown_table(evals) + [""]
    stats = seed_statistics(evals)
    if stats:
        md += ["## Over Monte Carlo seeds (mean / std / median)", "",
               "| group | runs | " + " | ".join(h for h, _ in COLUMNS[2:]) + " |",
               "|---|---|" + "---|" * (len(COLUMNS) - 2)]
        for g, n, st in stats:
            cells = [("-" if v is None else f"{v[0]:.4g} / {v[1]:.2g} / {v[2]:.4g}") for v in st.values()]
            md.append(f"| {g} | {n} | " + " | ".join(cells) + " |")
        md.append("")
    md += [f"![{p.stem}]({p.name})" for p in pngs]
    md_path = out_dir / "report.md"
    write_text_atomic(md_path, "\n".join(md) + "\n")
    html_path = out_dir / "report.html"
    write_text_atomic(html_path, _html(title, md, pngs))
    return md_path, html_path


def _html(title, md_lines, pngs) -> str:
    body = []
    table = []
    for line in md_lines:
        if line.startswith("|"):
            if set(line.replace("|", "").strip()) <= set("-"):
                continue
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            tag = "th" if not table else "td"
            table.append("<tr>" + "".join(f"<{tag}>{html.escape(c)}</{tag}>" for c in cells) + "</tr>")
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
            body.append(f"<p>{html.escape(line)}</p>")
    if table:
        body.append("<table>" + "".join(table) + "</table>")
    for p in pngs:
        data = base64.b64encode(p.read_bytes()).decode()
        body.append(f'<figure><img src="data:image/png;base64,{data}" alt="{p.stem}"><figcaption>{p.stem}</figcaption></figure>')
    style = ("body{font-family:sans-serif;margin:2em;max-width:1400px}table{border-collapse:collapse;"
             "font-size:12px}td,th{border:1px solid #ccc;padding:3px 6px;text-align:right}"
             "th{background:#eee}img{max-width:100%}")
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>" + "\n".join(body) + "</body></html>\n")
