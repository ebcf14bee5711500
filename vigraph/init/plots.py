"""Plots of a sliding-window run: speed, roll and pitch over time against ground truth (like
Figs. 11-12 of RR-7530), and every window's residual with its verdict (why it failed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..types import InitResult, Trajectory
from .initializer import roll_pitch


def truth_at(gt: Trajectory, t_ns: np.ndarray, gravity: float):
    """(speed, roll, pitch) of the ground truth at t_ns (nearest sample)."""
    i = np.clip(np.searchsorted(gt.t_ns, t_ns), 0, len(gt.t_ns) - 1)
    speed = np.linalg.norm(gt.v_W[i], axis=1) if gt.v_W is not None else np.full(len(i), np.nan)
    rp = np.array([roll_pitch(R.T @ np.array([0, 0, -gravity])) for R in gt.R_W_B[i]])
    return speed, rp[:, 0], rp[:, 1]


def plot_windows(results: list[InitResult], gt: Trajectory | None, out_dir: str | Path,
                 gravity: float = 9.81, max_residual: float | None = None) -> list[Path]:
    """Write speed.png, roll.png, pitch.png and residual.png into out_dir; returns the paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io.atomic import atomic_write

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = results[0].t0_ns if results else 0
    ok = [r for r in results if r.ok]
    t = np.array([(r.t0_ns - t0) * 1e-9 for r in ok])
    est = {
        "speed": (np.array([np.linalg.norm(r.v_B0) for r in ok]), "speed [m/s]", 1.0),
        "roll": (np.array([r.roll for r in ok]), "roll [deg]", np.degrees(1.0)),
        "pitch": (np.array([r.pitch for r in ok]), "pitch [deg]", np.degrees(1.0)),
    }
    truth = None
    if gt is not None and gt.R_W_B is not None:
        tt = gt.t_ns[(gt.t_ns >= t0) & (gt.t_ns <= (results[-1].frame_t_ns[-1] if results else t0))]
        sp, ro, pi = truth_at(gt, tt, gravity)
        truth = ((tt - t0) * 1e-9, {"speed": sp, "roll": ro, "pitch": pi})
    paths = []
    for name, (vals, label, scale) in est.items():
        fig, ax = plt.subplots(figsize=(8, 3.2))
        if truth is not None:
            ax.plot(truth[0], truth[1][name] * scale, "k-", lw=1, label="ground truth")
        if len(ok):
            ax.plot(t, vals * scale, "o", ms=4, color="tab:red", label="closed form (window start)")
        else:  # no legend entry without points: say it on the plot
            ax.text(0.5, 0.5, f"no window passed ({len(results)} tried)", transform=ax.transAxes,
                    ha="center", va="center", color="tab:red")
        ax.set_xlabel("time [s]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        path = out_dir / f"{name}.png"
        with atomic_write(path, "wb") as fh:
            fig.savefig(fh, format="png", dpi=110)
        plt.close(fig)
        paths.append(path)
    paths.append(_residual_plot(results, t0, out_dir, max_residual))
    return paths


def verdict_colours(verdicts) -> dict:
    """A colour per window verdict: green is ok's alone, the refusals take tab10's other nine
    in turn (tab10's third is green: 'ill_conditioned' was drawn as ok)."""
    import matplotlib.pyplot as plt
    others = [plt.cm.tab10(k) for k in range(10) if k != 2]
    refused = [v for v in verdicts if v != "ok"]
    colours = {v: others[i % len(others)] for i, v in enumerate(refused)}
    colours["ok"] = plt.cm.tab10(2)
    return colours


def _residual_plot(results: list[InitResult], t0: int, out_dir: Path, max_residual: float | None) -> Path:
    """residual.png: each window's weighted RMS residual (about 1 when the noise model holds)
    at its start time, coloured by its verdict; windows refused before a solution (too few
    features, no excitation, ...) on a strip below, by reason."""
    import matplotlib.pyplot as plt

    from ..io.atomic import atomic_write
    fig, (ax, strip) = plt.subplots(2, 1, figsize=(8, 4.2), sharex=True, gridspec_kw={"height_ratios": [4, 1]})
    reasons = sorted({r.status for r in results}, key=lambda s: (s != "ok", s))
    colours = verdict_colours(reasons)
    unsolved = [s for s in reasons if not any(r.status == s and np.isfinite(r.residual) for r in results)]
    for s in reasons:
        rs = [r for r in results if r.status == s]
        t = np.array([(r.t0_ns - t0) * 1e-9 for r in rs])
        res = np.array([r.residual for r in rs])
        fin = np.isfinite(res)
        if fin.any():
            ax.semilogy(t[fin], res[fin], "o", ms=4, color=colours[s], label=f"{s} ({len(rs)})")
        if (~fin).any():
            strip.plot(t[~fin], np.full((~fin).sum(), unsolved.index(s) if s in unsolved else 0), "x",
                       color=colours[s], label=f"{s} ({(~fin).sum()}, no solution)")
    if max_residual is not None:
        ax.axhline(max_residual, color="k", ls="--", lw=1, label=f"max_residual {max_residual:g}")
    if not any(np.isfinite(r.residual) for r in results):
        ax.text(0.5, 0.5, f"no window reached a solution ({len(results)} tried)", transform=ax.transAxes,
                ha="center", va="center", color="tab:red")
    ax.set_ylabel("weighted RMS residual")
    ax.grid(alpha=0.3, which="both")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=7)
    strip.set_yticks(range(len(unsolved)), unsolved if unsolved else [], fontsize=7)
    strip.set_ylim(-0.5, max(len(unsolved), 1) - 0.5)
    strip.set_xlabel("window start [s]")
    strip.grid(alpha=0.3)
    fig.tight_layout()
    path = out_dir / "residual.png"
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=110)
    plt.close(fig)
    return path
