"""Evaluate one estimate against ground truth: load, associate, align, every metric.

An estimate is a run directory (trajectory.tum, with states.csv for covariances, velocity and
biases when present) or a trajectory file (TUM, EuRoC state csv, Kimera csv). Ground truth is an
EuRoC csv, a TUM file or an ASL dataset folder.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DatasetError, VigraphWarning
from ..io.dataset import read_ground_truth
from ..types import Trajectory
from . import metrics as M
from .align import Alignment, align, associate


@dataclass(frozen=True, eq=False)
class Evaluation:
    """One estimate scored against ground truth: its ``name``, the ``metrics`` (ATE, RPE, drift,
    NEES, ...), the associated and aligned estimate ``est``, the associated ground truth ``gt``
    and the ``alignment`` used."""
    name: str
    metrics: dict
    est: Trajectory      # associated and aligned
    gt: Trajectory       # associated
    alignment: Alignment
    nees: dict | None = None  # per-pose NEES series (position, orientation) in the filter's gauge


def load_estimate(path: str | Path) -> Trajectory:
    """A run directory, a trajectory file or a ROS bag (its pose topic: vigraph.io.rosbag)."""
    path = Path(path)
    from ..io.rosbag import is_bag
    if path.is_dir() and not is_bag(path):
        states = path / "states.csv"
        if states.exists():
            from ..io.states import read_states
            return read_states(states)
        tum = path / "trajectory.tum"
        if not tum.exists():
            raise DatasetError("not a run directory: no trajectory.tum or states.csv", path)
        from ..io.tum import read_tum
        return read_tum(tum, what="trajectory")
    return read_ground_truth(path, what="estimate file")  # the same readers: TUM / EuRoC csv / Kimera csv


def segments_of(path: str | Path) -> list[tuple[int, int]] | None:
    """The segments [(first, last frame time [ns])] of a run directory split at gaps (its
    summary.json ``segments``: each estimated in its own world frame), or None."""
    summary = Path(path) / "summary.json"
    if not Path(path).is_dir() or not summary.exists():
        return None
    import json
    try:
        segs = json.loads(summary.read_text()).get("segments")
    except (OSError, ValueError):
        return None
    return [(int(g["first_frame_t_ns"]), int(g["last_frame_t_ns"])) for g in segs] if segs else None


# Below this share of an estimate's poses scored, evaluate() says so.
MIN_SCORED_SHARE = 0.9


def _aligned(e: Trajectory, g: Trajectory, method: str, n_first, parts) -> tuple[Alignment, Trajectory, list]:
    """(the alignment, the estimate aligned, per part [(mask, alignment)]): one alignment, or
    with ``parts`` (masks of a run's segments, each in its own world frame) each part aligned on
    its own and the whole scored together in the ground truth's frame."""
    if not parts:
        al = align(e, g, method, n_first)
        return al, al.apply(e), []
    pieces, each = [], []
    for m in parts:
        al_k = align(e.select(m), g.select(m), method, n_first)
        pieces.append(al_k.apply(e.select(m)))
        each.append((m, al_k))
    def cat(name):
        vals = [getattr(t, name) for t in pieces]
        return None if any(v is None for v in vals) else np.concatenate(vals)
    ea = Trajectory(cat("t_ns"), cat("p_W"), cat("R_W_B"), cat("v_W"), cat("b_g"), cat("b_a"), cat("cov"))
    return each[0][1], ea, each


def evaluate(est: Trajectory, gt: Trajectory, method: str = "posyaw", n_first: int | None = None,
             rpe_lengths=None, name: str = "estimate", max_gap_ns: int = 20_000_000,
             segments: list[tuple[int, int]] | None = None) -> Evaluation:
    """All metrics of one estimate (JSON-ready dict in Evaluation.metrics). Ground truth that
    covers less than MIN_SCORED_SHARE of the estimate's poses is warned about (the metrics
    score only the part it covers; ``poses_scored_share``). ``segments``: a run split at gaps
    (:func:`segments_of`): each segment aligned on its own (its own world frame), scored alone
    (``segments`` in the metrics) and all together (the metrics at the top)."""
    e, g = associate(est, gt, max_gap_ns)
    parts = None
    if segments and len(segments) > 1:
        parts = [(e.t_ns >= a) & (e.t_ns <= b) for a, b in segments]
        parts = [m for m in parts if m.sum() >= 2]
        keep = np.any(parts, axis=0) if parts else np.zeros(len(e), bool)
        e, g = e.select(keep), g.select(keep)
        parts = [m[keep] for m in parts]
    share = len(e) / max(len(est), 1)
    if share < MIN_SCORED_SHARE:
        t0 = est.t_ns[0]
        warnings.warn(f"{name}: only {len(e)} of {len(est)} estimated poses ({100 * share:.0f}%) have ground truth "
                      f"within {max_gap_ns * 1e-6:.0f} ms: the ground truth covers {(gt.t_ns[0] - t0) * 1e-9:.1f} to "
                      f"{(gt.t_ns[-1] - t0) * 1e-9:.1f} s of the estimate's 0 to {(est.t_ns[-1] - t0) * 1e-9:.1f} s, "
                      f"and the metrics score that part only", VigraphWarning, stacklevel=2)
    al, ea, each = _aligned(e, g, method, n_first, parts)
    out = {"name": name, "alignment": method, "aligned_on": n_first or "all",
           "poses_matched": len(e), "poses_estimated": len(est), "poses_scored_share": share,
           "path_length_m": float(M.path_distances(g.p_W)[-1]),
           "duration_s": float((g.t_ns[-1] - g.t_ns[0]) * 1e-9),
           "ate": M.ate(ea, g)}
    out["ate_pct_of_distance"] = (100 * out["ate"]["translation"]["rmse"] / out["path_length_m"]
                                  if out["path_length_m"] > 0 else float("nan"))
    if each:
        out["segments"] = []
        for m, al_k in each:
            ek, gk = e.select(m), g.select(m)
            seg = {"first_t_ns": int(ek.t_ns[0]), "last_t_ns": int(ek.t_ns[-1]), "poses": int(m.sum()),
                   "path_length_m": float(M.path_distances(gk.p_W)[-1]), "ate": M.ate(al_k.apply(ek), gk)}
            seg["ate_pct_of_distance"] = (100 * seg["ate"]["translation"]["rmse"] / seg["path_length_m"]
                                          if seg["path_length_m"] > 0 else float("nan"))
            out["segments"].append(seg)
    elif len(e) >= 3:
        s = align(e, g, "sim3", n_first if (n_first or 0) > 1 else None).s
        out["sim3_scale"] = s
        out["scale_error_pct"] = M.scale_error_pct(s)
    if ea.R_W_B is not None and g.R_W_B is not None:
        out["rpe_frames"] = M.rpe_frames(ea, g, 1)
        out["rpe"] = M.rpe_lengths(ea, g, rpe_lengths)
        out.update(M.drift_and_tilt(ea, g))
    nees = None
    if e.cov is not None:
        # in the estimator's own gauge: aligned on its first pose (position and yaw), where a
        # filter's or smoother's covariance starts; aligned on all poses, the first poses' errors
        # grow by the alignment's shift while their covariance is near zero (NEES ~1e5)
        nees = M.nees(_aligned(e, g, "posyaw", 1, parts)[1], g)
    if nees is not None:
        lo, hi = M.nees_bounds(3)
        fin = {k: v[np.isfinite(v)] for k, v in nees.items()}  # (the poses with a covariance)
        out["nees"] = {k: {"mean": float(np.mean(v)), "median": float(np.median(v)),
                           "bounds_95_single_pose": [lo, hi], "gauge": "first pose (position + yaw)",
                           "fraction_inside": float(np.mean((v >= lo) & (v <= hi))),
                           "poses_with_covariance": int(len(v))}
                       for k, v in fin.items()}
    return Evaluation(name, out, ea, g, al, nees)


def load_gt(path: str | Path, topic: str | None = None) -> Trajectory:
    """Ground truth from an EuRoC csv, a TUM file, an ASL dataset folder or a ROS bag (its
    ``topic``, or the one found from the message types)."""
    return read_ground_truth(Path(path), topic=topic)
