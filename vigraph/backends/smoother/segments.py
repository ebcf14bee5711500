"""The batch solved in time segments, in parallel and joined exactly (docs/long_recording.md
"Split batch"; the sub-map idea of Tectonic SAM, Ni, Steedly & Dellaert, ICRA 2007).

The frames 0..n-1 are cut into K segments [a_s, a_s+1). Every factor belongs to one segment
(:class:`BatchProblem`: the segment of its latest frame), so the graph's error is the sum of the
segments' errors. A variable touched only by segment s's factors is *interior* to s; one touched
by two or more segments is *shared*. With V_s the variables touched both by a segment < s and by
a segment >= s (the boundary between s-1 and s):

1. Each segment's factors are linearised and its interior eliminated (in a worker, sparse, by
   GTSAM): the reduced factor R_s on its shared variables, the Schur complement
   G_bb - G_bi G_ii^-1 G_ib, g_b - G_bi G_ii^-1 g_i (GTSAM's information form 1/2 x'Gx - g'x).
2. The boundary problem, a chain: forward messages M_0 = 0, M_s+1 = the marginal of M_s + R_s
   onto V_s+1; backward messages N_K = 0, N_s = the marginal of R_s + N_s+1 onto V_s. M_s + N_s
   is the whole graph's information on V_s, exactly (each side's own variables integrated out),
   so its solution is the shared variables' step.
3. Each segment's interior step by back-substitution given its shared variables' (a worker),
   and the segment's error after the step.

Steps 1-3 are one Gauss-Newton step of the whole graph, equal to the monolithic one up to
rounding. Levenberg-Marquardt wraps them: lambda I added to every variable (in the segment where
it first appears), a step kept when the total error falls (lambda / 10), else lambda x 10 -
GTSAM's defaults (lambdaInitial 1e-5, factor 10, upper bound 1e5; relative and absolute error
decrease 1e-5 end it). A kept step's worker also returns its segment's reduced factor at the new
point, so an iteration costs one graph build and two linearisations per segment.

Covariances (exact marginals of the whole graph in the memory of one segment): segment s's
linearised factors plus M_s and N_s+1 hold all the graph's information on s's variables, so
GTSAM's marginals of that small graph are the whole graph's. The messages enter as HessianFactors
on one key or a pair of keys, whose sum is the message (elimination sums every factor on a
variable before it pivots, so the pieces need not be positive on their own).

Workers: the problem (data and settings, no GTSAM objects) is given to each worker once (a
WorkerPool's initializer, or Dask's scatter); a task carries a segment's index and values.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve

import gtsam

from ...memory import peak_rss_mb, roomy_allocator, roomy_enter, roomy_exit
from gtsam.symbol_shorthand import X

from .factors import GAUGE_FREE_INFO, joint_covariances, linearize, marginals

# Levenberg-Marquardt as GTSAM's defaults (LevenbergMarquardtParams)
LAMBDA_INITIAL = 1e-5
LAMBDA_FACTOR = 10.0
LAMBDA_UPPER = 1e5
RELATIVE_TOL = 1e-5
ABSOLUTE_TOL = 1e-5

# a variable's dimension by its symbol's character (the smoother's keys)
_DIMS = {"x": 6, "c": 6, "e": 6, "v": 3, "b": 6, "l": 3, "d": 1}


def key_dim(key: int) -> int:
    """The tangent dimension of one of the smoother's variables, by its symbol."""
    return _DIMS[chr(gtsam.Symbol(key).chr())]


@dataclass
class Info:
    """A Gaussian in information form on ``keys``: 1/2 x'Gx - g'x (x the keys' stacked steps)."""
    keys: list
    G: np.ndarray
    g: np.ndarray

    @staticmethod
    def empty() -> "Info":
        """No information, on no keys."""
        return Info([], np.zeros((0, 0)), np.zeros(0))

    @staticmethod
    def of(gfg) -> "Info":
        """The sum of a GaussianFactorGraph's factors."""
        if gfg.size() == 0:
            return Info.empty()
        H = gtsam.HessianFactor(gfg)
        A = H.augmentedInformation()
        return Info(list(H.keys()), A[:-1, :-1].copy(), A[:-1, -1].copy())

    def offsets(self) -> dict:
        """key -> (start, stop) of its block in G and g."""
        out, o = {}, 0
        for k in self.keys:
            out[k] = (o, o + key_dim(k))
            o += key_dim(k)
        return out

    def plus(self, other: "Info") -> "Info":
        """The product of the two Gaussians (their informations added, on the union of keys)."""
        mine = set(self.keys)
        keys = list(self.keys) + [k for k in other.keys if k not in mine]
        out = Info(keys, np.zeros((0, 0)), np.zeros(0))
        off = out.offsets()
        n = sum(key_dim(k) for k in keys)
        G, g = np.zeros((n, n)), np.zeros(n)
        for part in (self, other):
            idx = np.concatenate([np.arange(*off[k]) for k in part.keys]) if part.keys else np.zeros(0, int)
            G[np.ix_(idx, idx)] += part.G
            g[idx] += part.g
        out.G, out.g = G, g
        return out

    def marginal(self, keep) -> "Info":
        """The marginal on the keys of ``keep`` (all of them must be here): the others eliminated."""
        keep = [k for k in self.keys if k in keep]
        drop = [k for k in self.keys if k not in set(keep)]
        if not drop:
            return self
        off = self.offsets()
        ik = _index(off, keep)
        idr = _index(off, drop)
        c = cho_factor(self.G[np.ix_(idr, idr)])
        Gdk = self.G[np.ix_(idr, ik)]
        X = cho_solve(c, np.column_stack([Gdk, self.g[idr]]))
        G = self.G[np.ix_(ik, ik)] - Gdk.T @ X[:, :-1]
        g = self.g[ik] - Gdk.T @ X[:, -1]
        return Info(keep, 0.5 * (G + G.T), g)

    def solve(self) -> dict:
        """The step of each key (G x = g)."""
        x = cho_solve(cho_factor(self.G), self.g)
        return {k: x[a:b] for k, (a, b) in self.offsets().items()}

    def factors(self) -> list:
        """HessianFactors on one key or a pair of keys whose sum is this Gaussian (module docstring)."""
        off = self.offsets()
        out = []
        for i, ki in enumerate(self.keys):
            a, b = off[ki]
            out.append(gtsam.HessianFactor(ki, self.G[a:b, a:b], self.g[a:b], 0.0))
            for kj in self.keys[i + 1:]:
                c, d = off[kj]
                Z1, Z2 = np.zeros((b - a, b - a)), np.zeros((d - c, d - c))
                out.append(gtsam.HessianFactor(ki, kj, Z1, self.G[a:b, c:d], np.zeros(b - a), Z2,
                                               np.zeros(d - c), 0.0))
        return out


def _index(off: dict, keys) -> np.ndarray:
    return np.concatenate([np.arange(*off[k]) for k in keys]) if keys else np.zeros(0, int)


@dataclass
class Structure:
    """Which segment's factors touch which variable: ``interior[s]`` the keys only segment s
    touches, ``shared[s]`` its keys that others touch too, ``damped[s]`` the keys whose damping
    it adds (those it is the first to touch), ``boundary[s]`` V_s (s = 1..K-1; 0 and K empty)."""
    interior: list
    shared: list
    damped: list
    boundary: list

    @staticmethod
    def of(keys_per_segment: list) -> "Structure":
        """From the keys each segment's factors touch."""
        first, last = {}, {}
        for s, keys in enumerate(keys_per_segment):
            for k in keys:
                first.setdefault(k, s)
                last[k] = s
        K = len(keys_per_segment)
        interior = [[k for k in ks if first[k] == last[k]] for ks in keys_per_segment]
        shared = [[k for k in ks if first[k] != last[k]] for ks in keys_per_segment]
        damped = [[k for k in ks if first[k] == s] for s, ks in enumerate(keys_per_segment)]
        boundary = [set() for _ in range(K + 1)]
        for k in first:
            for s in range(first[k] + 1, last[k] + 1):
                boundary[s].add(k)
        return Structure(interior, shared, damped, boundary)


def chain(reduced: list, boundary: list) -> tuple[list, list]:
    """The forward and backward messages (module docstring, step 2): M[s], N[s] on V_s."""
    K = len(reduced)
    M = [Info.empty() for _ in range(K + 1)]
    N = [Info.empty() for _ in range(K + 1)]
    for s in range(K - 1):
        M[s + 1] = M[s].plus(reduced[s]).marginal(boundary[s + 1])
    for s in range(K - 1, 0, -1):
        N[s] = reduced[s].plus(N[s + 1]).marginal(boundary[s])
    return M, N


def shared_steps(M: list, N: list) -> dict:
    """The step of every shared variable: the solution of M_s + N_s on each boundary V_s."""
    out = {}
    for s in range(1, len(M) - 1):
        out.update(M[s].plus(N[s]).solve())
    return out


# ---------------------------------------------------------------- the workers' side

_PROBLEM = None  # the problem of this worker process (WorkerPool's initializer)


def set_problem(problem) -> None:
    """This process's problem (a worker's initializer, or here for LocalExecutor)."""
    global _PROBLEM
    _PROBLEM = problem


def _problem(p):
    return _PROBLEM if p is None else p


def _damping(keys, lam: float) -> list:
    """lambda I on each key: a JacobianFactor sqrt(lambda) I (the matrices and models made once
    per dimension: made per key they were most of the cost)."""
    parts = {d: (np.sqrt(lam) * np.eye(d), np.zeros(d), gtsam.noiseModel.Unit.Create(d)) for d in set(_DIMS.values())}
    return [gtsam.JacobianFactor(k, *parts[key_dim(k)]) for k in keys]


def _linear(problem, kind: str, graph, values, damped, lam: float):
    # smart factors summed in runs (factors.linearize: far less memory); without any, GTSAM's
    # own linearize (linearize walks the factors in Python: 70k of a segment's bundle adjustment)
    gfg = linearize(graph, values) if _problem(problem).has_smart(kind) else graph.linearize(values)
    if lam > 0:
        for f in _damping(damped, lam):
            gfg.push_back(f)
    return gfg


def _reduce(gfg, interior, shared) -> Info:
    if not shared:
        return Info.empty()
    _, rest = gfg.eliminatePartialSequential(list(interior)) if interior else (None, gfg)
    info = Info.of(rest)
    return info.marginal(set(shared)) if set(info.keys) != set(shared) else info


def task_keys(problem, s: int, kind: str) -> list:
    """The keys segment s's factors touch."""
    return list(_problem(problem).graph(s, kind).keyVector())


def task_reduce(problem, s: int, kind: str, values, interior, shared, damped, lam: float):
    """(R_s, segment s's error) at ``values`` (step 1)."""
    graph = _problem(problem).graph(s, kind)
    return _reduce(_linear(problem, kind, graph, values, damped, lam), interior, shared), graph.error(values)


def task_step(problem, s: int, kind: str, values, interior, shared, damped, lam: float,
              steps: dict, next_lam: float):
    """Segment s's step (step 3) at ``lam`` given its shared variables' ``steps``: (the new
    values of its keys, its error there, R_s there at ``next_lam``)."""
    graph = _problem(problem).graph(s, kind)
    gfg = _linear(problem, kind, graph, values, damped, lam)
    given = gtsam.VectorValues()
    for k in shared:
        given.insert(k, steps[k])
    if interior:
        bn, _ = gfg.eliminatePartialSequential(list(interior))
        delta = bn.optimize(given)
    else:
        delta = gtsam.VectorValues()
    for k in shared:
        if not delta.exists(k):  # optimize(given) returns the given ones too
            delta.insert(k, steps[k])
    new = values.retract(delta)
    err = graph.error(new)
    return new, err, _reduce(_linear(problem, kind, graph, new, damped, next_lam), interior, shared)


def task_marginals(problem, s: int, kind: str, values, M: Info, N: Info, frames, keys: list) -> tuple:
    """The whole graph's marginal covariances from segment s's factors and its messages (module
    docstring): (keyframe -> 9x9 of ``frames``, key -> covariance of ``keys``, keyframe -> why
    for those refused: a refused query costs only its own keyframes, a refused segment only its
    own; whether the segment's covariances are anchored). A segment whose system GTSAM's Cholesky
    test refuses in every ordering - its absolute position uncertainty, grown over the
    kilometres before it, beyond 2^12 times the IMU's position tie (docs/smoother.md "The gauge at
    iSAM2's horizon": the 30-minute circle from 750 s on) - is solved again with the gauge anchor
    the incremental smoothers use on their oldest keyframe: its first keyframe's position brought
    to the gauge cap (factors.gauge_cap_m), so its covariances are absolute up to the cap there."""
    p = _problem(problem)
    gfg = linearize(p.graph(s, kind), values)
    for part in (M, N):
        for f in part.factors():
            gfg.push_back(f)
    anchored = False
    try:
        marg = marginals(gfg, values)
    except RuntimeError as e:
        why = " ".join(str(e).split())[:200]
        cap = p.factors.gauge_cap_m
        A = np.diag(np.r_[np.full(3, np.sqrt(GAUGE_FREE_INFO)), np.full(3, 1.0 / cap)])
        gfg.push_back(gtsam.JacobianFactor(X(int(frames[0])), A, np.zeros(6), gtsam.noiseModel.Unit.Create(6)))
        try:
            marg, anchored = marginals(gfg, values), True
        except RuntimeError:
            return {}, {}, {j: why for j in frames}, False
    missing = {}
    covs = joint_covariances(marg, frames, missing)
    other = {}
    for k in keys:
        try:
            other[k] = marg.marginalCovariance(k)
        except RuntimeError:
            pass
    return covs, other, missing, anchored


def _measured(fn, problem, *args):
    """fn's result and this worker's peak RSS [MB] so far (fn run with a plain process's
    allocator: memory.roomy_allocator)."""
    with roomy_allocator():
        out = fn(problem, *args)
    return out, peak_rss_mb()


# Segments kept where they are solved (a Dask worker's memory, WorkerSegments): (solve, segment)
# -> [its values, the last step's values or None]
_HELD: dict = {}


def held_put(problem, token: str, s: int, values) -> None:
    """Keep segment s's ``values`` here for the solve ``token``; while any segment is kept, the
    allocator stays roomy (memory.roomy_enter: trimmed after each task, the next one's heap
    was faulted in again)."""
    _HELD[(token, s)] = [values, None]
    roomy_enter()


def held_reduce(problem, token: str, s: int, kind: str, interior, shared, damped, lam: float):
    """task_reduce at the segment's kept values."""
    return task_reduce(problem, s, kind, _HELD[(token, s)][0], interior, shared, damped, lam)


def held_step(problem, token: str, s: int, kind: str, interior, shared, damped, lam: float,
              steps: dict, next_lam: float):
    """task_step from the segment's kept values: (its error after the step, R_s there); the
    new values kept beside the old until :func:`held_commit`."""
    h = _HELD[(token, s)]
    new, err, reduced = task_step(problem, s, kind, h[0], interior, shared, damped, lam, steps, next_lam)
    h[1] = new
    return err, reduced


def held_commit(problem, token: str, s: int) -> None:
    """The last step's values become the segment's (the step was kept)."""
    h = _HELD[(token, s)]
    h[0], h[1] = h[1], None


def held_marginals(problem, token: str, s: int, kind: str, extra, M: Info, N: Info, frames, keys: list):
    """task_marginals at the segment's kept values and ``extra`` (the messages' keys it does not
    hold)."""
    values = gtsam.Values(_HELD[(token, s)][0])
    values.insert(extra)
    return task_marginals(problem, s, kind, values, M, N, frames, keys)


def held_take(problem, token: str, s: int, give: bool = True):
    """The segment's values, no longer kept (None unless ``give``)."""
    h = _HELD.pop((token, s), None)
    if h is not None:
        roomy_exit()
    return h[0] if give and h is not None else None


# ---------------------------------------------------------------- the master's side

def _identity(x):
    return x


class LocalExecutor:
    """Runs the tasks here, one after the other (one worker). ``each`` wraps the loop over a
    pass's segments (a progress bar with the pass's ETA), as for the executors below."""

    holds = False  # the segments' values stay with the solver (MasterSegments)

    def __init__(self, problem, each=_identity):
        self.each = each
        self.workers, self.worker_peak_rss_mb = 1, None  # here: the process's own
        set_problem(problem)

    def map(self, fn, *iterables) -> list:
        """fn(problem, *args) for each args of the zipped iterables, in order."""
        args = list(zip(*iterables))
        return [fn(None, *args[i]) for i in self.each(range(len(args)))]

    def close(self, exc=None) -> None:
        """Done (``exc``: the exception that ended the work, if any)."""
        set_problem(None)


class PoolExecutor:
    """``workers`` local processes (vigraph.process_pool), each given the problem once; any
    process takes any task, so the segments' values travel with their tasks (MasterSegments)."""

    holds = False

    def __init__(self, problem, workers: int, each=_identity):
        from ...process_pool import WorkerPool
        self.each, self.workers, self.worker_peak_rss_mb = each, workers, 0.0
        self._ctx = WorkerPool(workers, initializer=set_problem, initargs=(problem,))
        self.pool = self._ctx.__enter__()

    def map(self, fn, *iterables) -> list:
        """As LocalExecutor.map, on the pool."""
        futs = [self.pool.submit(_measured, fn, None, *args) for args in zip(*iterables)]
        return _gather(self, futs)

    def close(self, exc: BaseException | None = None) -> None:
        """Shut the pool down; with ``exc``, terminate its workers at once."""
        self._ctx.__exit__(type(exc) if exc else None, exc, None)


class DaskExecutor:
    """A Dask scheduler's workers (``address``); the problem scattered to each once, and each
    segment's values kept on one of them while it is solved (WorkerSegments)."""

    holds = True

    def __init__(self, problem, address: str, each=_identity):
        from dask.distributed import Client
        self.each, self.worker_peak_rss_mb = each, 0.0
        self.client = Client(address)
        self.addresses = sorted(self.client.scheduler_info().get("workers", {}))
        self.workers = len(self.addresses)
        self.ref = self.client.scatter(problem, broadcast=True)

    def map_on(self, fn, homes: list, *iterables) -> list:
        """fn(problem, *args) for each args, task i on the worker at ``homes[i]`` (where its
        segment is kept), in order."""
        futs = [self.client.submit(_measured, fn, self.ref, *args, workers=[home], allow_other_workers=False,
                                   pure=False) for home, args in zip(homes, zip(*iterables))]
        return _gather(self, futs)

    def map(self, fn, *iterables) -> list:
        """As LocalExecutor.map, on the scheduler's workers, as a pool takes them: one task per
        worker in flight, the next submitted as one finishes. Submitted all at once, the
        scheduler placed them by its duration guesses (a new task's are unknown) and one
        worker could be left with the longer half of the segments."""
        from dask.distributed import as_completed
        args = list(zip(*iterables))
        index = {}  # a future's key -> its task's place
        done = as_completed()

        def submit(i):
            f = self.client.submit(_measured, fn, self.ref, *args[i], pure=False)
            index[f.key] = i
            done.add(f)

        ahead = min(max(1, self.workers), len(args))
        for i in range(ahead):
            submit(i)
        out = [None] * len(args)
        nxt = ahead
        for _ in self.each(range(len(args))):
            f = next(done)
            if nxt < len(args):
                submit(nxt)
                nxt += 1
            r, rss = f.result()
            self.worker_peak_rss_mb = max(self.worker_peak_rss_mb, rss)
            out[index[f.key]] = r
        return out

    def close(self, exc=None) -> None:
        """Disconnect from the scheduler."""
        self.client.close()


def _gather(ex, futs) -> list:
    """The futures' results in order (through ``ex.each``); ex.worker_peak_rss_mb their peak."""
    out = []
    for i in ex.each(range(len(futs))):
        r, rss = futs[i].result()
        ex.worker_peak_rss_mb = max(ex.worker_peak_rss_mb, rss)
        out.append(r)
    return out


def executor(problem, workers: int = 1, dask: str | None = None, each=_identity):
    """Dask's workers at the scheduler ``dask``, else ``workers`` local processes, else here."""
    if dask:
        with _dask_errors(dask):
            return DaskExecutor(problem, dask, each)
    if workers > 1:
        return PoolExecutor(problem, workers, each)
    return LocalExecutor(problem, each)


@contextmanager
def _dask_errors(address: str):
    """Dask missing or its scheduler out of reach as the user's error (one line, exit 2)."""
    from ...errors import VigraphError
    try:
        yield
    except ImportError:
        raise VigraphError("--dask needs the dask[distributed] package (pip install 'dask[distributed]')") from None
    except OSError as e:  # no scheduler there
        raise VigraphError(f"--dask {address}: cannot reach the scheduler ({e})") from None


def dask_worker_count(address: str) -> int:
    """The workers of the Dask scheduler at ``address`` (at least 1)."""
    with _dask_errors(address):
        from dask.distributed import Client
        with Client(address) as client:
            return max(1, len(client.scheduler_info().get("workers", {})))


def _roomy(fn, *args):
    """fn(*args) with a plain process's allocator (memory.roomy_allocator)."""
    with roomy_allocator():
        return fn(*args)


class _DaskSubmit:
    """submit(fn, *args) -> a future (its result()) on a Dask client's workers."""

    def __init__(self, client):
        self.client = client

    def submit(self, fn, *args):
        """fn(*args) on a worker (with a plain process's allocator: memory.roomy_allocator)."""
        return self.client.submit(_roomy, fn, *args, pure=False)


@contextmanager
def chunk_workers(workers: int, dask: str | None, sharing: int):
    """Where the warm start's chunks run beside the main process (warm_start.py): the Dask
    scheduler at ``dask``, or ``workers`` local processes (vigraph.process_pool.WorkerPool,
    the cores' BLAS threads shared by ``sharing`` processes). Yields an object whose
    submit(fn, *args) returns a future."""
    if dask:
        with _dask_errors(dask):
            from dask.distributed import Client
            client = Client(dask)
        try:
            yield _DaskSubmit(client)
        finally:
            client.close()
        return
    from ...process_pool import WorkerPool
    with WorkerPool(workers, sharing=sharing) as pool:
        yield pool


@dataclass
class SegmentedResult:
    """The solution, the graph's error before and after, the Levenberg-Marquardt iterations."""
    values: object
    error_before: float
    error_after: float
    iterations: int


class MasterSegments:
    """The segments' values kept by the solver and sent with each task (an executor whose
    processes take any task: the local pool, or here)."""

    def __init__(self, solver, values):
        self.sv, self.values, self._new = solver, values, None

    def _sub(self, s: int):
        st = self.sv.st
        return self.values.extract(st.interior[s] + st.shared[s])

    def _args(self, lam: float):
        K, st = self.sv.p.segments, self.sv.st
        return (range(K), [self.sv.kind] * K, [self._sub(s) for s in range(K)], st.interior, st.shared,
                st.damped, [lam] * K)

    def reduce(self, lam: float) -> tuple[list, list]:
        """(R_s, error_s) of every segment at its values (step 1, damped by ``lam``)."""
        out = self.sv.ex.map(task_reduce, *self._args(lam))
        return [r for r, _ in out], [e for _, e in out]

    def step(self, lam: float, steps: list, next_lam: float) -> tuple[list, list]:
        """(error_s, R_s) after every segment's step (step 3) given its shared variables'
        ``steps``; the new values kept until :meth:`commit`."""
        K = self.sv.p.segments
        res = self.sv.ex.map(task_step, *self._args(lam), steps, [next_lam] * K)
        self._new = [new for new, _, _ in res]
        return [e for _, e, _ in res], [r for _, _, r in res]

    def commit(self) -> None:
        """The last step kept: its values become the segments'."""
        for new in self._new:
            self.values.update(new)
        self._new = None

    def marginals(self, M: list, N: list, frames: list, keys: list) -> list:
        """task_marginals of every segment at its values and the messages' keys."""
        K, st = self.sv.p.segments, self.sv.st
        subs = [self.values.extract(sorted(set(st.interior[s] + st.shared[s]) | set(M[s].keys) | set(N[s + 1].keys)))
                for s in range(K)]
        return self.sv.ex.map(task_marginals, range(K), [self.sv.kind] * K, subs, M[:K], N[1:], frames,
                              [keys if s == 0 else [] for s in range(K)])

    def close(self, keep: bool) -> None:
        """Done (the solver's values are the segments' already)."""


class WorkerSegments(MasterSegments):
    """Each segment's values kept on one Dask worker from the start to the end of the solve
    (the held_* tasks): an iteration sends a segment only its shared variables' steps and the
    damping, and brings back its error and R_s, not its values both ways (0.66 MB of pickled
    Values per 30 s segment, through the scheduler: a lab's cluster is where that multiplies).
    Segment s lives on worker s mod n. :meth:`close` brings the values back once."""

    def __init__(self, solver, values):
        import uuid
        super().__init__(solver, values)
        ex, K = solver.ex, solver.p.segments
        self.token = uuid.uuid4().hex
        self.homes = [ex.addresses[s % len(ex.addresses)] for s in range(K)]
        self._map(held_put, [self._sub(s) for s in range(K)])

    def _map(self, fn, *iterables) -> list:
        K = self.sv.p.segments
        return self.sv.ex.map_on(fn, self.homes, [self.token] * K, range(K), *iterables)

    def _held_args(self, lam: float):
        K, st = self.sv.p.segments, self.sv.st
        return [self.sv.kind] * K, st.interior, st.shared, st.damped, [lam] * K

    def reduce(self, lam: float) -> tuple[list, list]:
        """As MasterSegments.reduce, at the values each worker keeps."""
        out = self._map(held_reduce, *self._held_args(lam))
        return [r for r, _ in out], [e for _, e in out]

    def step(self, lam: float, steps: list, next_lam: float) -> tuple[list, list]:
        """As MasterSegments.step; the new values wait on the workers for :meth:`commit`."""
        res = self._map(held_step, *self._held_args(lam), steps, [next_lam] * self.sv.p.segments)
        return [e for e, _ in res], [r for _, r in res]

    def commit(self) -> None:
        """As MasterSegments.commit, on the workers."""
        self._map(held_commit)

    def marginals(self, M: list, N: list, frames: list, keys: list) -> list:
        """As MasterSegments.marginals; each worker is sent only the messages' keys it lacks."""
        K, st = self.sv.p.segments, self.sv.st
        extra = [self.values.extract(sorted((set(M[s].keys) | set(N[s + 1].keys)) - set(st.interior[s] + st.shared[s])))
                 for s in range(K)]
        return self._map(held_marginals, [self.sv.kind] * K, extra, M[:K], N[1:], frames,
                         [keys if s == 0 else [] for s in range(K)])

    def close(self, keep: bool) -> None:
        """The segments no longer kept on the workers; ``keep``: their values into the solver's
        (a segment's shared variables are the same in every segment that holds them)."""
        for new in self._map(held_take, [keep] * self.sv.p.segments):
            if keep and new is not None:
                self.values.update(new)


class SegmentedSolver:
    """Levenberg-Marquardt of ``problem``'s graph by segments (module docstring) on ``ex``."""

    def __init__(self, problem, ex, kind: str = "solve"):
        self.p, self.ex, self.kind = problem, ex, kind
        K = problem.segments
        keys = ex.map(task_keys, range(K), [kind] * K)
        self.st = Structure.of(keys)

    def _segments(self, values) -> MasterSegments:
        """Where the segments' values are kept during a solve: on the workers when the executor
        pins tasks to them (Dask), else here."""
        return (WorkerSegments if self.ex.holds else MasterSegments)(self, values)

    def optimize(self, values, max_iterations: int) -> SegmentedResult:
        """Levenberg-Marquardt from ``values`` (updated in place: on a failure to the last kept
        step, as far as the workers can still give it)."""
        segs = self._segments(values)
        try:
            result = self._levenberg_marquardt(segs, max_iterations)
        except BaseException:
            try:
                segs.close(keep=True)
            except Exception:  # the workers' copies are lost with them: the start stays
                pass
            raise
        segs.close(keep=True)
        return result

    def _levenberg_marquardt(self, segs: MasterSegments, max_iterations: int) -> SegmentedResult:
        K = self.p.segments
        lam = LAMBDA_INITIAL
        reduced, errors = segs.reduce(lam)
        error = float(sum(errors))
        before, iters = error, 0
        while iters < max_iterations:
            M, N = chain(reduced, self.st.boundary)
            steps = shared_steps(M, N)
            del M, N
            # each segment only its boundary's steps (all of them to each was K x the data sent)
            mine = [{k: steps[k] for k in self.st.shared[s]} for s in range(K)]
            errors, candidates = segs.step(lam, mine, lam / LAMBDA_FACTOR)
            new_error = float(sum(errors))
            iters += 1
            if new_error < error:
                segs.commit()
                reduced = candidates
                done = (error - new_error) < ABSOLUTE_TOL or (error - new_error) / max(error, 1e-300) < RELATIVE_TOL
                error, lam = new_error, lam / LAMBDA_FACTOR
                if done:
                    break
            else:
                lam *= LAMBDA_FACTOR
                if lam > LAMBDA_UPPER:
                    break
                reduced, _ = segs.reduce(lam)
        return SegmentedResult(segs.values, before, error, iters)

    def marginals(self, values, keys: list) -> tuple[dict, dict]:
        """The whole graph's marginal covariances: (keyframe -> 9x9 GTSAM-tangent [pose,
        velocity], key -> covariance of ``keys``, keyframe -> why for those refused, the segments
        whose covariances are anchored: task_marginals)."""
        K = self.p.segments
        segs = self._segments(values)
        try:
            reduced, _ = segs.reduce(0.0)
            M, N = chain(reduced, self.st.boundary)
            frames = [range(self.p.bounds[s], self.p.bounds[s + 1]) for s in range(K)]
            res = segs.marginals(M, N, frames, keys)
        finally:
            segs.close(keep=False)
        covs, other, missing, anchored = {}, {}, {}, []
        for s, (c, o, m, a) in enumerate(res):
            covs.update(c)
            other.update(o)
            missing.update(m)
            if a:
                anchored.append(s)
        return covs, other, missing, anchored


class Covariances:
    """marginalCovariance(key) over a dict (what calib.summary asks)."""

    def __init__(self, covs: dict):
        self.covs = covs

    def marginalCovariance(self, key: int) -> np.ndarray:
        """The covariance of ``key``."""
        return self.covs[key]

