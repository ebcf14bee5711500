"""Many runs: datasets x back-ends x seeds from a MATRIX.yaml, on a local process pool or an
existing Dask cluster, resumable, ending with one comparison report per dataset.

MATRIX.yaml::

    datasets:
      - name: circle                      # simulated once per seed
        simulate: {scenario: msckf-circle, duration: 20, set: [camera.pixel_noise=0.5]}
      - name: v101                        # a dataset on disk (seeds do not apply)
        path: ../shared/data/euroc/V1_01_easy
    backends:
      - {name: isam2, backend: smoother, set: [smoother.mode=isam2]}
      - {name: msckf, backend: msckf}
    seeds: [0, 1, 2]
    set: [init.pixel_noise=0.5, smoother.pixel_noise=0.5, msckf.pixel_noise=0.5]
    align: posyaw

Keys: ``datasets`` (each a ``name`` and exactly one of ``path``, a dataset folder (relative to
the matrix file), or ``simulate``: ``scenario`` as `vigraph simulate --scenario` (a replay's file
relative to the matrix file), ``duration`` [s], ``set``: simulator overrides), ``backends`` (each
a ``name`` for the reports, the ``backend`` of `vigraph run --backend` (default smoother),
``set``: run overrides), ``seeds`` (the simulator's), ``set`` (overrides for every run, before
the back-end's), ``align`` (the reports' alignment: se3, sim3, posyaw, none). The whole matrix is
checked before any work (a bad entry: one line, exit 2). An example to copy:
examples/batch_matrix.yaml.

Layout of --out: datasets/<name>_seed<N>/ (simulated), runs/<dataset>_<backend>_seed<N>/ (run
directories; one with summary.json is finished and skipped when the batch is restarted; a failed
one holds error.txt), reports/<dataset>/report.md and .html (every back-end and seed; runs of a
back-end over seeds are summarised as mean / std / median).
"""

from __future__ import annotations

import json
import traceback
from dataclasses import dataclass
from pathlib import Path

import yaml

from .errors import ConfigError, VigraphError


@dataclass(frozen=True)
class Job:
    """One run of a batch: the dataset (its name, folder, and how to simulate it when simulated),
    the back-end entry (its name, RunConfig backend and --set overrides), the seed, and the run
    directory ``out``."""
    dataset: str
    backend_name: str
    seed: int
    dataset_path: str        # existing folder, or where the simulation goes
    simulate: dict | None    # {scenario, duration, set}
    backend: str
    sets: tuple
    out: str

    @property
    def name(self) -> str:
        """The run directory's name: <dataset>_<backend>_seed<N>."""
        return Path(self.out).name


def load_matrix(path: str | Path) -> dict:
    """Read and check a MATRIX.yaml (module docstring) as a whole before any work: datasets
    (their paths exist, scenarios and simulator ``set`` keys are valid), backends (registered,
    their ``set`` keys with the matrix's valid for a run), seeds, set, align; a ConfigError
    names the file, the entry and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: matrix file not found")
    try:
        m = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: invalid YAML: {e}") from None
    unknown = set(m) - {"datasets", "backends", "seeds", "set", "align"}
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {', '.join(sorted(unknown))}")
    for key in ("datasets", "backends"):
        if not m.get(key):
            raise ConfigError(f"{path}: '{key}' must list at least one entry")
    for d in m["datasets"]:
        if not isinstance(d, dict) or "name" not in d or (("path" in d) == ("simulate" in d)):
            raise ConfigError(f"{path}: each dataset needs a name and exactly one of path / simulate")
    for b in m["backends"]:
        if not isinstance(b, dict) or "name" not in b:
            raise ConfigError(f"{path}: each backend needs a name")
    m.setdefault("seeds", [0])
    m.setdefault("set", [])
    m.setdefault("align", "posyaw")
    from .eval.align import ALIGNMENTS  # (here: the CLI reads this module's docstring at start-up)
    if m["align"] not in ALIGNMENTS:
        raise ConfigError(f"{path}: align: {m['align']!r} is not one of {', '.join(ALIGNMENTS)}")
    m["_root"] = str(path.parent.resolve())
    _check_entries(m, path)
    return m


def _strings(value, where: str) -> list:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{where}: a list of key=value strings, got {value!r}")
    return value


def _check_entries(m: dict, path: Path) -> None:
    """Every entry of a loaded matrix as its run will read it (no work done)."""
    from .backends import get_backend
    from .config import RunConfig, SimConfig, apply_overrides
    root = Path(m["_root"])
    for key in ("datasets", "backends"):
        names = [e["name"] for e in m[key]]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(f"{path}: {key}: the name {dup[0]!r} is used twice (run folders are named by it)")
    if not isinstance(m["seeds"], list) or not all(isinstance(s, int) and not isinstance(s, bool) for s in m["seeds"]):
        raise ConfigError(f"{path}: seeds: a list of whole numbers, got {m['seeds']!r}")
    common = _strings(m["set"], f"{path}: set")
    for d in m["datasets"]:
        where = f"{path}: dataset {d['name']!r}"
        if "path" in d:
            p = Path(d["path"])
            p = p if p.is_absolute() else root / p
            if not p.exists():
                raise ConfigError(f"{where}: path {p} not found")
            continue
        spec = d["simulate"]
        if not isinstance(spec, dict) or "scenario" not in spec:
            raise ConfigError(f"{where}: simulate needs a mapping with a scenario")
        unknown = set(spec) - {"scenario", "duration", "set"}
        if unknown:
            raise ConfigError(f"{where}: simulate: unknown key(s) {', '.join(sorted(unknown))} (scenario, duration, set)")
        scenario = str(spec["scenario"])
        if scenario.startswith("replay:"):
            gt = Path(scenario[len("replay:"):])
            if not (gt if gt.is_absolute() else root / gt).exists():
                raise ConfigError(f"{where}: the replayed ground truth {gt} is not found (relative to {root})")
        elif scenario not in ("seed-random", "msckf-circle"):
            raise ConfigError(f"{where}: unknown scenario {scenario!r} (seed-random, msckf-circle, replay:<file>)")
        try:
            apply_overrides(SimConfig(), [f"duration={spec.get('duration', 30.0)}",
                                          *_strings(spec.get("set", []), f"{where}: set")])
        except ConfigError as e:
            raise ConfigError(f"{where}: {e}") from None
    for b in m["backends"]:
        where = f"{path}: backend {b['name']!r}"
        unknown = set(b) - {"name", "backend", "set"}
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))} (name, backend, set)")
        try:
            get_backend(b.get("backend", "smoother"))
            apply_overrides(RunConfig(backend=b.get("backend", "smoother")),
                            [*common, *_strings(b.get("set", []), f"{where}: set")])
        except ConfigError as e:
            raise ConfigError(f"{where}: {e}") from None


def jobs_of(matrix: dict, out: Path) -> list[Job]:
    """Every (dataset, back-end, seed) job of a loaded matrix, with its run directory under
    ``out``."""
    root = Path(matrix["_root"])
    jobs = []
    for d in matrix["datasets"]:
        seeds = matrix["seeds"] if "simulate" in d else [0]
        for seed in seeds:
            if "simulate" in d:
                dpath = out / "datasets" / f"{d['name']}_seed{seed}"
            else:
                p = Path(d["path"])
                dpath = p if p.is_absolute() else (root / p)
            spec = d.get("simulate")
            if spec is not None and str(spec["scenario"]).startswith("replay:"):
                gt = Path(str(spec["scenario"])[len("replay:"):])  # relative to the matrix file
                spec = {**spec, "scenario": f"replay:{gt if gt.is_absolute() else root / gt}"}
            for b in matrix["backends"]:
                sets = tuple(matrix["set"]) + tuple(b.get("set", []))
                jobs.append(Job(d["name"], b["name"], int(seed), str(dpath), spec,
                                b.get("backend", "smoother"), sets,
                                str(out / "runs" / f"{d['name']}_{b['name']}_seed{seed}")))
    return jobs


def run_job(job: Job) -> tuple[str, str]:
    """Simulate (if needed, once per dataset and seed) and run; returns (run name, status)."""
    from .config import RunConfig, SimConfig, apply_overrides
    from .io.atomic import write_text_atomic
    out = Path(job.out)
    if (out / "summary.json").exists():
        return job.name, _status(json.loads((out / "summary.json").read_text()), "skipped (finished)")
    try:
        dpath = Path(job.dataset_path)
        if job.simulate is not None and not (dpath / "mav0" / "sim.yaml").exists():
            from .frontends.sim import simulate, write_dataset
            spec = dict(job.simulate)
            cfg = SimConfig(duration=float(spec.get("duration", 30.0)))
            cfg = apply_overrides(cfg, list(spec.get("set", [])))
            try:
                write_dataset(simulate(spec["scenario"], cfg, seed=job.seed), dpath)
            except VigraphError as e:
                if "already exists" not in str(e):  # another worker simulated it first
                    raise
        from .pipeline import run
        rcfg = apply_overrides(RunConfig(backend=job.backend), list(job.sets))
        res = run(dpath, rcfg, out, overwrite=True)
        return job.name, _status(res.summary, "ok")
    except Exception as e:  # one failed run must not stop the batch
        from .io.atomic import atomic_directory
        with atomic_directory(out, "run", overwrite=True) as tmp:  # a run folder holding why it failed
            write_text_atomic(tmp / "error.txt", f"{type(e).__name__}: {e}\n\n{traceback.format_exc()}")
        return job.name, f"failed: {str(e).splitlines()[0] if str(e) else type(e).__name__}"


def _status(summary: dict, ok: str) -> str:
    """A finished run's status: ``ok``, or 'diverged: ...' when its estimate diverged (summary.json
    ``divergence``: the batch counts it failed)."""
    d = summary.get("divergence")
    return ok if not d else f"diverged at {d['at_s']:.1f} s: {d['why']}"


def run_batch(matrix_path: str | Path, out: str | Path, workers: int = 2, dask_address: str | None = None,
              progress: bool = True) -> dict:
    """Run every job of the matrix at ``matrix_path`` into ``out`` (finished runs are skipped) on
    ``workers`` local processes or the Dask scheduler at ``dask_address``, then write one
    comparison report per dataset. Returns {'runs': name -> status, 'reports': [paths]}."""
    from .io.outputs import open_folder
    matrix = load_matrix(matrix_path)
    out = Path(out)
    jobs = jobs_of(matrix, out)
    inputs = [matrix_path, *{j.dataset_path for j in jobs if j.simulate is None}]
    if dask_address:
        _dask()  # refused before the output folder is made (it was left holding only its marker)
    out = open_folder(out, "batch", ["datasets", "runs", "reports"], inputs, continues=True)
    # simulate each (dataset, seed) once before fanning out the back-ends over it
    first_per_dataset = {}
    for j in jobs:
        first_per_dataset.setdefault(j.dataset_path, j)
    results = {}
    for phase in (list(first_per_dataset.values()), [j for j in jobs if j not in first_per_dataset.values()]):
        results.update(_execute(phase, workers, dask_address, progress))
    reports = _reports(matrix, jobs, out)
    return {"runs": results, "reports": reports}


def _dask():
    """(dask.distributed's Client, as_completed), or the one-line error without it."""
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise VigraphError("--dask needs the dask[distributed] package (pip install 'dask[distributed]')") from None
    return Client, as_completed


def _ground_truths(jobs) -> str:
    """The report's ground-truth line for a dataset's jobs: its one path, or, when each seed
    simulated its own (datasets/NAME_seedK), their folder and how many (one seed's path named
    them all before; issue 44)."""
    paths = sorted({str(j.dataset_path) for j in jobs})
    if len(paths) == 1:
        return paths[0]
    parent = {str(Path(x).parent) for x in paths}
    where = f"{parent.pop()}/" if len(parent) == 1 else ""
    return f"each run's own: {len(paths)} datasets in {where}" + ", ".join(Path(x).name for x in paths)


def _execute(jobs, workers, dask_address, progress) -> dict:
    if not jobs:
        return {}
    if dask_address:
        Client, as_completed = _dask()
        client = Client(dask_address)
        try:
            futures = client.map(run_job, jobs, pure=False)
            done = as_completed(futures)
            it = done
            if progress:
                from .progress import bar
                it = bar(done, desc="batch runs", total=len(futures))
            return dict(f.result() for f in it)
        finally:
            client.close()
    if workers <= 1:
        it = jobs
        if progress:
            from .progress import bar
            it = bar(jobs, desc="batch runs")
        return dict(run_job(j) for j in it)
    from concurrent.futures import as_completed

    from .process_pool import WorkerPool
    with WorkerPool(workers) as ex:  # Ctrl-C stops the workers with the batch
        futs = [ex.submit(run_job, j) for j in jobs]
        it = as_completed(futs)
        if progress:
            from .progress import bar
            it = bar(it, desc="batch runs", total=len(futs))
        return dict(f.result() for f in it)


def _reports(matrix, jobs, out: Path) -> list[str]:
    from .eval import evaluate, load_estimate, load_gt
    from .eval.evaluate import segments_of
    from .eval.report import write_report
    made = []
    by_dataset: dict[str, list[Job]] = {}
    for j in jobs:
        by_dataset.setdefault(j.dataset, []).append(j)
    for name, js in by_dataset.items():
        evals, runs = [], []
        for j in js:
            run_dir = Path(j.out)
            if not (run_dir / "summary.json").exists():
                continue
            try:
                gt = load_gt(j.dataset_path)
                evals.append(evaluate(load_estimate(run_dir), gt, matrix["align"],
                                      name=f"{j.backend_name}_seed{j.seed}", segments=segments_of(run_dir)))
                runs.append((run_dir, gt))
            except VigraphError:
                continue
        if evals:
            from .io.atomic import atomic_directory
            target = out / "reports" / name
            with atomic_directory(target, "batch", overwrite=True) as tmp:
                md, _ = write_report(evals, tmp, title=f"vigraph batch: {name}",
                                     gt_name=_ground_truths(js), runs=runs)
            made.append(str(target / Path(md).name))
    return made
