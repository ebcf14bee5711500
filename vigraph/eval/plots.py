"""Evaluation plots (matplotlib, Agg): trajectory top view, errors over time, RPE boxplots,
NEES with chi-square bounds. Every function draws one or more Evaluations (overlaid), writes a
PNG atomically and returns its path.

One colour per back-end, in shades per Monte Carlo seed (runs named <label>_seed<N>:
:func:`group_of`, which the report's seed statistics share); where the runs' errors differ by more than LOG_RATIO (a dead-reckoning baseline
beside filters) the error axes are logarithmic, and the top view is framed on the ground truth
(a run that leaves it is said in the legend), so no run flattens the others."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from . import metrics as M

SEED_RE = re.compile(r"^(.*?)[_-]?seed[_-]?\d+$")


def group_of(name: str) -> str:
    """Runs named <label>_seed<N> are Monte Carlo repetitions of <label>."""
    m = SEED_RE.match(name)
    return m.group(1) if m else name


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


# Errors of the runs spanning more than this ratio are drawn on a log axis.
LOG_RATIO = 20.0
_SHADES = ("Blues", "Oranges", "Greens", "Reds", "Purples", "Greys", "YlOrBr", "PuRd", "BuGn", "GnBu")


def colours(evals) -> list:
    """A colour per evaluation: one hue per group (back-end), a shade per run of the group (seed);
    a group of one run gets the hue's default colour."""
    plt = _plt()
    groups: dict[str, list[int]] = {}
    for i, ev in enumerate(evals):
        groups.setdefault(group_of(ev.name), []).append(i)
    out = [None] * len(evals)
    for g, (name, idx) in enumerate(groups.items()):
        if len(idx) == 1:
            out[idx[0]] = f"C{g % 10}"
            continue
        cmap = plt.get_cmap(_SHADES[g % len(_SHADES)])
        for k, i in enumerate(idx):
            out[i] = cmap(0.45 + 0.5 * k / max(len(idx) - 1, 1))
    return out


def _spread(values) -> bool:
    """True when positive ``values`` span more than LOG_RATIO (a log axis shows them all)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x) and x > 0], float)
    return v.size >= 2 and v.max() / v.min() > LOG_RATIO


def _save(fig, path: Path) -> Path:
    from ..io.atomic import atomic_write
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=100)
    _plt().close(fig)
    return path


def trajectory_top(evals, path: Path, loops: dict | None = None) -> Path:
    """Top view (x-y) of the ground truth and every aligned estimate -> PNG at ``path``;
    ``loops``: an estimate's name -> its accepted loops' (t_query_ns, t_match_ns), drawn as
    thin lines between the two keyframes on it (loops.csv)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 6))
    g = evals[0].gt
    lo, hi = g.p_W[:, :2].min(0), g.p_W[:, :2].max(0)
    pad = 0.25 * max(float(np.max(hi - lo)), 1e-3)
    lo, hi = lo - pad, hi + pad
    ax.plot(g.p_W[:, 0], g.p_W[:, 1], "k-", lw=2, alpha=0.6, label="ground truth")
    for ev, c in zip(evals, colours(evals)):
        p = ev.est.p_W[:, :2]
        out = np.any((p < lo) | (p > hi), axis=1).mean()
        label = ev.name + (f" ({100 * out:.0f}% of it outside the frame)" if out > 0.01 else "")
        ax.plot(p[:, 0], p[:, 1], "-", lw=1, color=c, label=label)
        pairs = np.asarray((loops or {}).get(ev.name, []), dtype=np.int64).reshape(-1, 2)
        rows = np.searchsorted(ev.est.t_ns, pairs)
        ok = np.all(rows < len(ev.est.t_ns), axis=1)
        rows = rows[ok]
        ok = np.all(ev.est.t_ns[rows] == pairs[ok], axis=1)
        for i, (q, m) in enumerate(rows[ok]):
            ax.plot(p[[q, m], 0], p[[q, m], 1], "-", lw=0.4, alpha=0.5, color=c,
                    label=f"{ev.name}: {int(ok.sum())} loops" if i == 0 else None)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"top view ({evals[0].alignment.method} alignment)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def errors_over_time(evals, path: Path) -> Path:
    """Position (and rotation) error of every estimate over time -> PNG at ``path``."""
    plt = _plt()
    has_rot = all(ev.est.R_W_B is not None and ev.gt.R_W_B is not None for ev in evals)
    fig, axes = plt.subplots(2 if has_rot else 1, 1, figsize=(8, 5 if has_rot else 3), sharex=True,
                             squeeze=False)
    trans, rot = [], []
    t0 = min(int(ev.gt.t_ns[0]) for ev in evals)  # one clock for runs that start at different times
    for ev, c in zip(evals, colours(evals)):
        t = (ev.gt.t_ns - t0) * 1e-9
        e = np.linalg.norm(ev.est.p_W - ev.gt.p_W, axis=1)
        trans.append(float(np.median(e)))
        axes[0, 0].plot(t, e, color=c, lw=1, label=ev.name)
        if has_rot:
            r = M.rotation_angles_deg(ev.gt.R_W_B, ev.est.R_W_B)
            rot.append(float(np.median(r)))
            axes[1, 0].plot(t, r, color=c, lw=1)
    if _spread(trans):
        axes[0, 0].set_yscale("log")
    if has_rot and _spread(rot):
        axes[1, 0].set_yscale("log")
    axes[0, 0].set_ylabel("translation error [m]")
    axes[0, 0].legend(fontsize=8)
    if has_rot:
        axes[1, 0].set_ylabel("rotation error [deg]")
    axes[-1, 0].set_xlabel("time [s]")
    for ax in axes[:, 0]:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def rpe_boxplots(evals, path: Path) -> Path | None:
    """Box plots of the relative translation error per segment length -> PNG at ``path`` (None when
    no estimate has RPE)."""
    plt = _plt()
    if not all("rpe" in ev.metrics for ev in evals):
        return None
    lengths = [r["length_m"] for r in evals[0].metrics["rpe"]]
    fig, ax = plt.subplots(figsize=(8, 3.8))
    width = 0.8 / len(evals)
    medians = []
    for k, (ev, c) in enumerate(zip(evals, colours(evals))):
        data = [np.array(r["errors_m"]) for r in ev.metrics["rpe"]]
        medians += [float(np.median(d)) for d in data if len(d)]
        pos = np.arange(len(data)) + (k - (len(evals) - 1) / 2) * width
        # the median a black line over the box (a light one vanished into its box)
        bp = ax.boxplot([d if len(d) else [np.nan] for d in data], positions=pos, widths=width * 0.9,
                        patch_artist=True, showfliers=False, medianprops={"color": "black", "linewidth": 1.6})
        for b in bp["boxes"]:
            b.set_facecolor(c)
            b.set_alpha(0.6)
        ax.plot([], [], "s", color=c, label=ev.name)
    if _spread(medians):
        ax.set_yscale("log")
    for k, r in enumerate(evals[0].metrics["rpe"]):
        if not any(len(ev.metrics["rpe"][k]["errors_m"]) for ev in evals):  # longer than the path
            ax.text(k, 0.5, "no pair of poses\nthat far apart", transform=ax.get_xaxis_transform(),
                    ha="center", va="center", fontsize=8, color="0.4")
    ax.set_xticks(np.arange(len(lengths)))
    ax.set_xticklabels([f"{L:.1f}" for L in lengths])
    ax.set_xlabel("sub-trajectory length [m]")
    ax.set_ylabel("relative translation error [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def nees_plot(evals, path: Path) -> Path | None:
    """NEES over time of the estimates with covariances (in their gauge: Evaluation.nees) and
    its 95% bounds -> PNG at ``path`` (None when none has one)."""
    plt = _plt()
    with_cov = [ev for ev in evals if ev.nees]
    if not with_cov:
        return None
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    lo, hi = M.nees_bounds(3)
    t0 = min(int(ev.gt.t_ns[0]) for ev in with_cov)
    for ev, c in zip(with_cov, colours(with_cov)):
        n = ev.nees
        t = (ev.gt.t_ns - t0) * 1e-9
        for ax, key in zip(axes, ("position", "orientation")):
            if key in n:
                ax.semilogy(t, n[key], color=c, lw=0.8, label=ev.name)
    for ax, key in zip(axes, ("position", "orientation")):
        ax.axhline(3, color="k", lw=0.8, label="3: a consistent estimate's mean (3 dof)")
        ax.axhline(lo, color="k", ls="--", lw=0.8)
        ax.axhline(hi, color="k", ls="--", lw=0.8, label="95% bounds (3 dof)")
        ax.set_ylabel(f"NEES {key}")
        ax.grid(alpha=0.3, which="both")
    # above the plots, not over them: a legend inside hid the first seconds (issue 44)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=min(len(labels), 3), fontsize=8, frameon=False)
    axes[1].set_xlabel("time [s]")
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.045 * ((len(labels) + 2) // 3)))
    return _save(fig, path)


def all_plots(evals, out_dir: Path, prefix: str = "", loops: dict | None = None) -> list[Path]:
    """Every plot of the evaluations into ``out_dir`` (file names prefixed by ``prefix``; the
    top view with ``loops``, as :func:`trajectory_top`): the paths written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    made = [trajectory_top(evals, out_dir / f"{prefix}trajectory_top.png", loops),
            errors_over_time(evals, out_dir / f"{prefix}errors.png"),
            rpe_boxplots(evals, out_dir / f"{prefix}rpe.png"),
            nees_plot(evals, out_dir / f"{prefix}nees.png")]
    return [p for p in made if p is not None]
