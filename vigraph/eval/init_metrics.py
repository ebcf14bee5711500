"""Initialisation metrics over an init.csv (vigraph init) against ground truth: per window the
gravity-direction error [deg], the velocity error [m/s and % of the speed] and the bias errors,
and their statistics over the windows that succeeded."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..init.driver import INIT_CSV_COLUMNS
from ..io.table import parse_ns, read_text
from ..types import Trajectory
from .metrics import _stats

N_COLS = len(INIT_CSV_COLUMNS.split(","))


def read_init_csv(path: str | Path) -> list[dict]:
    """The rows of an init.csv as dicts (columns of vigraph.init.INIT_CSV_COLUMNS); a malformed row
    is a DatasetError with file and line."""
    path = Path(path)
    rows = []
    names = INIT_CSV_COLUMNS.split(",")
    for i, raw in enumerate(read_text(path, "init.csv").splitlines(), 1):
        s = raw.strip()
        if not s or s.startswith("#") or s.startswith("t0_ns"):
            continue
        parts = s.split(",")
        if len(parts) != N_COLS:
            raise DatasetError(f"expected {N_COLS} columns, got {len(parts)}", path, i)
        row = {"t0_ns": parse_ns(parts[0], path, i), "status": parts[1]}
        try:
            for k, v in zip(names[2:], parts[2:]):
                row[k] = float(v)
        except ValueError:
            raise DatasetError("non-numeric value", path, i) from None
        rows.append(row)
    if not rows:
        raise DatasetError("init.csv has no rows", path)
    return rows


def is_init_csv(path: Path) -> bool:
    """True if the file starts with init.csv's header."""
    try:
        with open(path, encoding="utf-8") as fh:
            return fh.readline().strip().startswith("t0_ns,status")
    except (OSError, UnicodeDecodeError):
        return False


# Below this true speed [m/s] the velocity error is not given as a share of the speed.
MIN_SPEED_FOR_PCT = 0.05


def init_metrics(rows: list[dict], gt: Trajectory, gravity: float = 9.81) -> dict:
    """Statistics of the initialisation windows that passed against the ground truth: gravity-
    direction error [deg], velocity error [m/s, and % of the speed for windows moving at
    MIN_SPEED_FOR_PCT or more], bias errors, and the count of windows per status (|g| =
    ``gravity`` [m/s^2])."""
    if gt.R_W_B is None:
        raise DatasetError("initialisation metrics need ground-truth orientations")
    ok = [r for r in rows if r["status"] == "ok"]
    g_err, v_err, v_rel, ba_err, bg_err = [], [], [], [], []
    for r in ok:
        t = r["t0_ns"]
        if t < gt.t_ns[0] or t > gt.t_ns[-1]:
            continue
        i = int(np.clip(np.searchsorted(gt.t_ns, t), 0, len(gt) - 1))
        R = gt.R_W_B[i]
        g_true = R.T @ np.array([0.0, 0.0, -gravity])
        g = np.array([r["gx"], r["gy"], r["gz"]])
        g_err.append(np.degrees(np.arccos(np.clip(g @ g_true / (np.linalg.norm(g) * gravity), -1, 1))))
        if gt.v_W is not None:
            v_true = R.T @ gt.v_W[i]
            dv = np.linalg.norm(np.array([r["vx"], r["vy"], r["vz"]]) - v_true)
            v_err.append(dv)
            if np.linalg.norm(v_true) >= MIN_SPEED_FOR_PCT:  # at rest a share of the speed says nothing
                v_rel.append(100 * dv / np.linalg.norm(v_true))
        if gt.b_a is not None:
            ba_err.append(np.linalg.norm(np.array([r["bax"], r["bay"], r["baz"]]) - gt.b_a[i]))
        if gt.b_g is not None:
            bg_err.append(np.linalg.norm(np.array([r["bgx"], r["bgy"], r["bgz"]]) - gt.b_g[i]))
    statuses = {}
    for r in rows:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    return {"windows": len(rows), "ok": len(ok), "statuses": statuses,
            "gravity_direction_error_deg": _stats(g_err), "velocity_error_mps": _stats(v_err),
            "velocity_error_pct_of_speed": _stats(v_rel), "accel_bias_error": _stats(ba_err),
            "gyro_bias_error": _stats(bg_err)}


def init_result_errors(init, gt: Trajectory, gravity: float = 9.81) -> dict:
    """init_metrics of one InitResult (gravity-direction, velocity and bias errors)."""
    row = {"status": init.status, "t0_ns": int(init.t0_ns)}
    for name, v in (("g", init.g_B0), ("v", init.v_B0), ("ba", init.b_a), ("bg", init.b_g)):
        row.update({f"{name}{c}": float(x) for c, x in zip("xyz", v)})
    return init_metrics([row], gt, gravity)
