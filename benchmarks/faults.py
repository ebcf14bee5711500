"""What a run does when a stream fails: every fault a user meets, made on data where the truth is
known, each back-end run on it as a user runs it, and what the user was told.

Bases (simulated, seed ``--seed``): a EuRoC V2_01 replay (tracks, ``--duration`` s); the same
trajectory rendered (images through the KLT, for the camera's faults); a TUM-VI room2 hand-held
walk played ``--fast`` times faster (for a sensor at its range). Faults, each a copy of its base
with the data changed as the device would have written it:

- IMU gaps of 0.1 / 0.5 / 2 / 5 s at 12 s (rows deleted, the camera running on);
- the IMU ending at 15 s, or starting 5 s late (streams that start or end apart);
- camera frames dropped for 1 s and for 10 s at 12 s (rows of data.csv and tracks.csv deleted);
- a 2 s camera blackout on the rendered base (the frames there black);
- the fast walk's IMU clipped at +-4 g and +-500 deg/s.

Each back-end runs as `vigraph run` in a process of its own. ATE (posyaw; a run split into
segments aligned segment by segment) against the clean run of the same back-end over the same
stretch (its rows in the faulted run's span, aligned alone); what the user was told (exit code,
summary.json's gaps and segments, a divergence). A wrong answer is an ATE beyond 2x the clean
one; an unannounced one is a wrong answer with exit 0 and nothing said.

    python benchmarks/faults.py [--duration 30] [--seed 3] [--backends msckf isam2 fixed-lag batch]
        [--cases ...] [--data DIR] [--out docs/faults.md]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vigraph.eval import evaluate, load_estimate, load_gt
from vigraph.eval.evaluate import segments_of

from real_modes import emit  # noqa: E402  (the benchmarks' shared table output)

SHARED = Path(os.environ.get("VIGRAPH_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
BACKENDS = {"msckf": ["--backend", "msckf"], "isam2": ["--mode", "isam2"], "fixed-lag": ["--mode", "fixed-lag"],
            "batch": ["--mode", "batch"], "graph-msckf": ["--backend", "graph-msckf"]}
# The bar: a fault costs at most this much of the clean run's ATE over the same stretch.
WRONG_RATIO = 2.0


def simulated(name: str, scenario: str, duration: float, seed: int, root: Path, render: bool = False) -> Path:
    """A simulated base dataset under ``root`` (made once)."""
    d = root / name
    if (d / "mav0").exists():
        return d
    from vigraph.config import SimConfig, with_values
    from vigraph.frontends.sim import simulate, write_dataset
    cfg = SimConfig(duration=duration)
    if render:
        cfg = with_values(cfg, {"camera.render": True})
    write_dataset(simulate(scenario, cfg, seed=seed), d)
    return d


def fast_replay(factor: float, root: Path) -> str:
    """TUM-VI room2's hand-held walk played ``factor`` times faster (a TUM file under root)."""
    src = SHARED / "tumvi" / "groundtruth" / "dataset-room2_512_16.txt"
    out = root / f"room2_x{factor:g}.txt"
    if not out.exists():
        rows = [ln.split() for ln in src.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
        t0 = float(rows[0][0])
        out.write_text("".join(f"{t0 + (float(r[0]) - t0) / factor:.6f} {' '.join(r[1:])}\n" for r in rows))
    return f"replay:{out}"


def copy_of(base: Path, dst: Path) -> Path:
    """A copy of ``base`` whose image folders are links (the faults change csv files)."""
    if dst.exists():
        shutil.rmtree(dst)
    for src in base.rglob("*"):
        rel = src.relative_to(base)
        if src.is_dir():
            continue
        target = dst / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        if src.suffix in (".png", ".jpg", ".jpeg"):
            os.symlink(src.resolve(), target)
        else:
            shutil.copy(src, target)
    return dst


def _rows(path: Path) -> tuple[str, list[str]]:
    lines = path.read_text().splitlines()
    return lines[0], lines[1:]


def drop_rows(path: Path, t_first: int, lo_s: float, hi_s: float) -> None:
    """Delete the rows of a csv whose stamp lies in [lo, hi) seconds from ``t_first``."""
    head, rows = _rows(path)
    keep = [r for r in rows if not lo_s <= (int(r.split(",")[0]) - t_first) * 1e-9 < hi_s]
    path.write_text("\n".join([head] + keep) + "\n")


def first_stamp(ds: Path) -> int:
    return int(_rows(ds / "mav0" / "cam0" / "data.csv")[1][0].split(",")[0])


def imu_gap(base, dst, at, length):
    d = copy_of(base, dst)
    drop_rows(d / "mav0" / "imu0" / "data.csv", first_stamp(base), at, at + length)
    return d


def frames_dropped(base, dst, at, length):
    d = copy_of(base, dst)
    for f in ("data.csv", "tracks.csv"):
        if (d / "mav0" / "cam0" / f).exists():
            drop_rows(d / "mav0" / "cam0" / f, first_stamp(base), at, at + length)
    return d


def blackout(base, dst, at, length):
    """The frames in [at, at + length) black (the images replaced, the rows kept)."""
    import cv2
    d = copy_of(base, dst)
    t0 = first_stamp(base)
    for img in (d / "mav0" / "cam0" / "data").iterdir():
        if at <= (int(img.stem) - t0) * 1e-9 < at + length:
            shape = cv2.imread(str(img), cv2.IMREAD_GRAYSCALE).shape
            img.unlink()
            cv2.imwrite(str(img), np.zeros(shape, np.uint8))
    return d


def clipped(base, dst, accel_g=4.0, gyro_dps=500.0):
    """The IMU's readings clipped at +-accel_g and +-gyro_dps (a consumer IMU's range)."""
    d = copy_of(base, dst)
    path = d / "mav0" / "imu0" / "data.csv"
    head, rows = _rows(path)
    a, w = accel_g * 9.80665, np.radians(gyro_dps)
    out = []
    for r in rows:
        v = r.split(",")
        x = [float(s) for s in v[1:7]]
        x = [min(max(q, -w), w) for q in x[:3]] + [min(max(q, -a), a) for q in x[3:]]
        out.append(",".join([v[0]] + [repr(q) for q in x]))
    path.write_text("\n".join([head] + out) + "\n")
    return d


def run_one(ds: Path, backend: str, out: Path) -> dict:
    cmd = [sys.executable, "-m", "vigraph.cli", "run", str(ds), "--out", str(out), "--overwrite", *BACKENDS[backend]]
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    r = {"rc": p.returncode, "wall_s": time.perf_counter() - t,
         "warnings": [ln for ln in p.stderr.splitlines() if ln.startswith("vigraph: warning")],
         "said": (p.stderr.strip().splitlines() or [""])[-1] if p.returncode not in (0, 3) else ""}
    if (out / "summary.json").exists() and p.returncode in (0, 3):
        r["summary"] = json.loads((out / "summary.json").read_text())
        r["traj"] = load_estimate(out)
        r["segments"] = segments_of(out)
    return r


def ate_of(traj, gt, segments=None) -> float:
    return evaluate(traj, gt, "posyaw", segments=segments).metrics["ate"]["translation"]["rmse"]


def told(r: dict) -> str:
    """What the run told the user, in a few words."""
    if "summary" not in r:
        return f"exit {r['rc']}: {r['said'][:100]}"
    s = r["summary"]
    out, groups = [], {}
    for g in s.get("gaps") or []:  # (stretches of one kind and outcome in one entry)
        groups.setdefault((g["kind"], g["done"].split(":")[0].split(" (")[0]), []).append(g["length_s"])
    for (kind, done), lengths in groups.items():
        n = f" x{len(lengths)}" if len(lengths) > 1 else ""
        span = f"{min(lengths):.2f}-{max(lengths):.2f}" if len(lengths) > 1 else f"{lengths[0]:.2f}"
        out.append(f"{kind}{n} {span} s: {done}")
    for k, v in ((s.get("streams") or {}).get("frames_without_imu") or {}).items():
        out.append(f"{v['seconds']:.1f} s of frames {k} the IMU not estimated")
    if len(s.get("segments") or []) > 1:
        out.append(f"{len(s['segments'])} segments")
    if s.get("divergence"):
        out.append(f"DIVERGED at {s['divergence']['at_s']:.1f} s")
    if s.get("failures_recovered"):
        out.append(f"{s['failures_recovered']} failures recovered")
    return "; ".join(dict.fromkeys(out)) or "nothing"


CASES = {
    "clean": ("replay", lambda b, d: b),
    "imu gap 0.1 s": ("replay", lambda b, d: imu_gap(b, d, 12.0, 0.1)),
    "imu gap 0.5 s": ("replay", lambda b, d: imu_gap(b, d, 12.0, 0.5)),
    "imu gap 2 s": ("replay", lambda b, d: imu_gap(b, d, 12.0, 2.0)),
    "imu gap 5 s": ("replay", lambda b, d: imu_gap(b, d, 12.0, 5.0)),
    "imu ends at 15 s": ("replay", lambda b, d: imu_gap(b, d, 15.0, 1e3)),
    "imu starts 5 s late": ("replay", lambda b, d: imu_gap(b, d, -1.0, 6.0)),
    "frames dropped 1 s": ("replay", lambda b, d: frames_dropped(b, d, 12.0, 1.0)),
    "frames dropped 10 s": ("replay", lambda b, d: frames_dropped(b, d, 12.0, 10.0)),
    "images: clean": ("rendered", lambda b, d: b),
    "images: 2 s blackout": ("rendered", lambda b, d: blackout(b, d, 8.0, 2.0)),
    "fast walk: clean": ("fast", lambda b, d: b),
    "fast walk: clipped 4 g / 500 deg/s": ("fast", lambda b, d: clipped(b, d)),
}
CLEAN_OF = {"replay": "clean", "rendered": "images: clean", "fast": "fast walk: clean"}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--rendered-duration", type=float, default=20.0)
    ap.add_argument("--fast", type=float, default=3.5, help="the hand-held walk's speed-up for the clipped IMU")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--backends", nargs="*", default=["msckf", "isam2", "fixed-lag", "batch"], choices=list(BACKENDS))
    ap.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    ap.add_argument("--data", type=Path, default=None, help="keep the base datasets here (made once)")
    ap.add_argument("--out", type=Path, default=None, help="also write the tables to this markdown file")
    args = ap.parse_args()
    root = args.data or Path(tempfile.mkdtemp(prefix="faults_"))
    root.mkdir(parents=True, exist_ok=True)
    v201 = f"replay:{SHARED / 'euroc' / 'groundtruth' / 'V2_01_easy.txt'}"
    bases = {}
    rows, results = [], {}
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        for case in args.cases:
            kind, make = CASES[case]
            if kind not in bases:
                bases[kind] = {"replay": lambda: simulated(f"v201_{args.duration:g}s_seed{args.seed}", v201, args.duration,
                                                           args.seed, root),
                               "rendered": lambda: simulated(f"v201_img_{args.rendered_duration:g}s_seed{args.seed}", v201,
                                                             args.rendered_duration, args.seed, root, render=True),
                               "fast": lambda: simulated(f"room2_x{args.fast:g}_{args.duration:g}s_seed{args.seed}",
                                                         fast_replay(args.fast, root), args.duration, args.seed, root)}[kind]()
            base = bases[kind]
            ds = make(base, work / case.replace(" ", "_").replace(":", "").replace("/", "_"))
            gt = load_gt(base)
            for b in args.backends:
                r = run_one(ds, b, work / "runs" / f"{b}_{len(results)}")
                results[(case, b)] = r
                clean = results.get((CLEAN_OF[kind], b))
                ate = ratio = None
                if "traj" in r:
                    ate = ate_of(r["traj"], gt, r["segments"])
                    if clean is not None and "traj" in clean:
                        t = r["traj"].t_ns
                        span = (clean["traj"].t_ns >= t[0]) & (clean["traj"].t_ns <= t[-1])
                        ref = ate_of(clean["traj"].select(span), gt) if span.sum() > 2 else None
                        ratio = ate / ref if ref else None
                        r["ref"] = ref
                wrong = ratio is not None and ratio > WRONG_RATIO
                said = told(r)
                unannounced = wrong and r["rc"] == 0 and said == "nothing"
                rows.append((case, b, r["rc"], ate, r.get("ref"), ratio, said, wrong, unannounced, r["wall_s"]))
                print(f"{case} / {b}: rc {r['rc']}, ATE {ate}, ratio {ratio}, told: {said}", file=sys.stderr, flush=True)
    lines = [f"`python benchmarks/faults.py --duration {args.duration:g} --seed {args.seed} --backends "
             f"{' '.join(args.backends)}`", "",
             "| case | back-end | exit | ATE [m] | clean, same stretch [m] | ratio | what the user was told | run [s] |",
             "|---|---|---|---|---|---|---|---|"]
    for case, b, rc, ate, ref, ratio, said, wrong, unann, wall in rows:
        f = lambda x, n=4: "-" if x is None else f"{x:.{n}f}"  # noqa: E731
        mark = " **(wrong, unannounced)**" if unann else (" (beyond 2x)" if wrong else "")
        lines.append(f"| {case} | {b} | {rc} | {f(ate)} | {f(ref)} | {f(ratio, 2)}{mark} | {said} | {wall:.1f} |")
    n_unann = sum(r[8] for r in rows)
    n_wrong = sum(r[7] for r in rows)
    lines += ["", f"Runs beyond {WRONG_RATIO:g}x the clean ATE: {n_wrong} of {len(rows)}; of those ending with exit 0 and "
              f"nothing said (an unannounced wrong answer): {n_unann}.", ""]
    emit(lines, args.out)


if __name__ == "__main__":
    main()
