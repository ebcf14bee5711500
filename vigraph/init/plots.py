"""Plots of a sliding-window run against ground truth: speed, roll and pitch over time
(like Figs. 11-12 of RR-7530)."""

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
                 gravity: float = 9.81) -> list[Path]:
    """Write speed.png, roll.png and pitch.png into out_dir; returns the paths."""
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
    return paths
