"""Every smoother mode on many seeds of one simulated sequence: do the solvers hold?

For each seed the sequence is simulated (clean tracks: the simulator's defaults), and each
mode runs as its own `vigraph run` process; the table gives what the run said (exit code,
failures recovered, rebuilds, restarts, a divergence named), the share of states.csv rows with
a covariance, the ATE (posyaw) and the back-end's wall time. The seeds default to 11-20: not
the ones the other benchmarks and the tests use (0-7).

    python benchmarks/seed_sweep.py [--scenario msckf-circle] [--duration 300] [--seeds 11 ... 20]
        [--modes isam2 fixed-lag batch] [--data DIR] [--out FILE.md]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vigraph.eval import evaluate, load_estimate, load_gt
from vigraph.eval.evaluate import segments_of

from real_modes import emit  # noqa: E402  (the benchmarks' shared table output)


def dataset(scenario: str, duration: float, seed: int, root: Path) -> Path:
    """The simulated dataset (made once under ``root``)."""
    from vigraph.config import SimConfig
    from vigraph.frontends.sim import simulate, write_dataset
    d = root / f"{scenario.replace(':', '_').replace('/', '_')}_{duration:g}s_seed{seed}"
    if not (d / "mav0").exists():
        write_dataset(simulate(scenario, SimConfig(duration=duration), seed=seed), d)
    return d


def run_mode(ds: Path, mode: str, out: Path) -> dict:
    cmd = [sys.executable, "-m", "vigraph.cli", "run", str(ds), "--out", str(out), "--overwrite"]
    cmd += ["--backend", "msckf"] if mode == "msckf" else ["--mode", mode]
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    row = {"mode": mode, "rc": p.returncode, "wall_s": time.perf_counter() - t}
    if not (out / "summary.json").exists():
        row["said"] = (p.stderr.strip().splitlines() or [""])[-1]
        return row
    s = json.loads((out / "summary.json").read_text())
    b = s.get("backend_stats") or {}
    traj = load_estimate(out)
    ev = evaluate(traj, load_gt(ds), "posyaw", segments=segments_of(out))
    row.update(failures=s["failures_recovered"], rebuilds=b.get("solver_rebuilds"), restarts=b.get("solver_restarts"),
               diverged=s.get("diverged_at_s"), cov_share=float(np.mean(traj.has_cov)), backend_s=s["wall_time_s"]["backend_s"],
               ate=ev.metrics["ate"]["translation"]["rmse"], messages=b.get("failure_messages", [])[:2])
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="msckf-circle")
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--seeds", type=int, nargs="*", default=list(range(11, 21)))
    ap.add_argument("--modes", nargs="*", default=["isam2", "fixed-lag", "batch"])
    ap.add_argument("--data", type=Path, default=None, help="keep the datasets here (made once)")
    ap.add_argument("--out", type=Path, default=None, help="also write the table to this markdown file")
    args = ap.parse_args()
    root = args.data or Path(tempfile.mkdtemp(prefix="seed_sweep_"))
    lines = [f"`python benchmarks/seed_sweep.py --scenario {args.scenario} --duration {args.duration:g} --seeds "
             f"{' '.join(map(str, args.seeds))} --modes {' '.join(args.modes)}`", "",
             "| seed | mode | exit | failures recovered | rebuilds | restarts | diverged at [s] | rows with a covariance "
             "| ATE [m] | back-end [s] |", "|---|---|---|---|---|---|---|---|---|---|"]
    rows = []
    with tempfile.TemporaryDirectory() as runs:
        for seed in args.seeds:
            ds = dataset(args.scenario, args.duration, seed, root)
            for mode in args.modes:
                r = run_mode(ds, mode, Path(runs) / f"{mode}_{seed}")
                r["seed"] = seed
                rows.append(r)
                if "ate" not in r:
                    lines.append(f"| {seed} | {mode} | {r['rc']} | {r.get('said', '')[:80]} |||||||")
                else:
                    div = "-" if r["diverged"] is None else f"{r['diverged']:.1f}"
                    lines.append(f"| {seed} | {mode} | {r['rc']} | {r['failures']} | {r['rebuilds']} | {r['restarts']} | "
                                 f"{div} | {100 * r['cov_share']:.0f}% | {r['ate']:.4f} | {r['backend_s']:.1f} |")
                print(lines[-1], file=sys.stderr, flush=True)
    ok = [r for r in rows if "ate" in r]
    lines += ["", "| mode | runs | exit 0 | failures recovered | restarts | diverged | rows with a covariance (min) "
              "| ATE mean / max [m] |", "|---|---|---|---|---|---|---|---|"]
    for mode in args.modes:
        m = [r for r in rows if r["mode"] == mode]
        k = [r for r in ok if r["mode"] == mode]
        if not k:
            continue
        lines.append(f"| {mode} | {len(m)} | {sum(r['rc'] == 0 for r in m)} | {sum(r['failures'] for r in k)} | "
                     f"{sum(r['restarts'] or 0 for r in k)} | {sum(r['diverged'] is not None for r in k)} | "
                     f"{100 * min(r['cov_share'] for r in k):.0f}% | {np.mean([r['ate'] for r in k]):.4f} / "
                     f"{max(r['ate'] for r in k):.4f} |")
    emit(lines, args.out)


if __name__ == "__main__":
    main()
