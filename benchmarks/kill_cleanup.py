"""What a killed command leaves (issue 44 item 5): `kill PID` (SIGTERM) and `kill -HUP PID`
during run (on images: the tracker's child process), simulate --render (its render workers),
track and batch (its worker pool), each a number of tries at a random moment; then SIGKILL,
after which the next command to the same --out must remove what was left.

    python benchmarks/kill_cleanup.py [--tries 10] [--commands run render track batch]
        [--signals TERM HUP KILL] [--data DIR --calib CAMCHAIN]

Each command starts in its own session; after the signal and its exit, a process still in
that session, a temporary sibling of --out (``.<name>.*.tmp``, ``.<name>.old-*``) or a new
``vigraph-*`` entry of the system's temporary folder counts as left. For SIGKILL (nothing can
clean up) the same command is run again to the same --out, and what is left after that counts.
Prints one row per command and signal: the tries, the exit codes seen, what was left.
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

SHARED = Path(os.environ.get("VIGRAPH_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
REAL = SHARED / "real_handheld" / "dmvio_room_70-90s"


def session_processes(sid: int) -> list[int]:
    """The live processes of session ``sid`` (zombies excluded)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":  # stat: state ppid pgrp session
            out.append(int(d.name))
    return out


def leftovers(out: Path, tmp_before: set) -> list[str]:
    """Temporary siblings of ``out`` and new vigraph entries of the system's temporary folder."""
    left = [p.name for p in out.parent.glob(f".{out.name}.*") if p.name.endswith(".tmp") or ".old-" in p.name]
    tmp_now = {p.name for p in Path(tempfile.gettempdir()).glob("vigraph-*")}
    return left + sorted(tmp_now - tmp_before)


def attempt(cmd: list[str], out: Path, sig: int, delay: float) -> tuple[int | None, list[str], list[int]]:
    """(exit code or None when it did not exit in 60 s, what was left, processes left)."""
    tmp_before = {p.name for p in Path(tempfile.gettempdir()).glob("vigraph-*")}
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    time.sleep(delay)
    if p.poll() is None:
        p.send_signal(sig)
    try:
        code = p.wait(60)
    except subprocess.TimeoutExpired:
        code = None
    time.sleep(2.0)  # children given their time to go
    procs = session_processes(p.pid)
    for q in procs:
        os.kill(q, signal.SIGKILL)
    if sig == signal.SIGKILL:  # nothing ran its clean-up: the next command to --out must
        again = cmd if cmd[1] == "batch" else cmd + ["--overwrite"]  # (batch resumes: no --overwrite)
        subprocess.run(again, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return code, leftovers(out, tmp_before), procs


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tries", type=int, default=10)
    ap.add_argument("--commands", nargs="*", default=["run", "render", "track", "batch"])
    ap.add_argument("--signals", nargs="*", default=["TERM", "HUP", "KILL"])
    ap.add_argument("--data", default=str(REAL), help="a dataset with cam0 images")
    ap.add_argument("--calib", default=str(REAL / "kalibr" / "camchain.yaml"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    vigraph = shutil.which("vigraph") or str(Path(sys.executable).parent / "vigraph")
    work = Path(tempfile.mkdtemp(prefix="kill-cleanup-"))
    matrix = work / "matrix.yaml"
    matrix.write_text("datasets:\n  - name: circle\n    simulate: {scenario: msckf-circle, duration: 10}\n"
                      "backends:\n  - {name: isam2, backend: smoother}\n  - {name: msckf, backend: msckf}\n"
                      "seeds: [0, 1]\n")
    calib = ["--calib", args.calib] if args.calib else []
    commands = {  # (command line given --out, the delay range [s] the signal comes in)
        "run": (lambda out: [vigraph, "run", args.data, *calib, "--out", str(out)], (0.5, 6.0)),
        "render": (lambda out: [vigraph, "simulate", "--scenario", "msckf-circle", "--duration", "15", "--render",
                                "--out", str(out)], (1.0, 15.0)),
        "track": (lambda out: [vigraph, "track", args.data, *calib, "--out", str(out)], (0.5, 3.5)),
        "batch": (lambda out: [vigraph, "batch", str(matrix), "--out", str(out)], (1.0, 20.0)),
    }
    print("| command | signal | tries | exit codes | tries leaving a process | tries leaving files | left (first) |")
    print("|---|---|---|---|---|---|---|")
    try:
        for name in args.commands:
            make, (lo, hi) = commands[name]
            for sname in args.signals:
                sig = getattr(signal, f"SIG{sname}")
                codes, with_procs, with_files, first = Counter(), 0, 0, ""
                for i in range(args.tries):
                    out = work / f"{name}-{sname}-{i}" / ("tracks.csv" if name == "track" else "out")
                    out.parent.mkdir()
                    code, left, procs = attempt(make(out), out, sig, rng.uniform(lo, hi))
                    codes[code] += 1
                    with_procs += bool(procs)
                    with_files += bool(left)
                    first = first or (", ".join(left[:2]) + (f"; pids {procs[:3]}" if procs else "") if left or procs else "")
                print(f"| {name} | {sname} | {args.tries} | {dict(codes)} | {with_procs} | {with_files} | {first or '-'} |",
                      flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
