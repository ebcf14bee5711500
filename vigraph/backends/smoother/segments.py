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

from ...memory import peak_rss_mb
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
    """fn's result and this worker's peak RSS [MB] so far."""
    return fn(problem, *args), peak_rss_mb()


# ---------------------------------------------------------------- the master's side

def _identity(x):
    return x


class LocalExecutor:
    """Runs the tasks here, one after the other (one worker). ``each`` wraps the loop over a
    pass's segments (a progress bar with the pass's ETA), as for the executors below."""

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
    """``workers`` local processes (vigraph.process_pool), each given the problem once."""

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
    """A Dask scheduler's workers (``address``); the problem scattered to each once."""

    def __init__(self, problem, address: str, each=_identity):
        from dask.distributed import Client
        self.each, self.worker_peak_rss_mb = each, 0.0
        self.client = Client(address)
        self.workers = len(self.client.scheduler_info().get("workers", {}))
        self.ref = self.client.scatter(problem, broadcast=True)

    def map(self, fn, *iterables) -> list:
        """As LocalExecutor.map, on the scheduler's workers."""
        futs = [self.client.submit(_measured, fn, self.ref, *args, pure=False) for args in zip(*iterables)]
        return _gather(self, futs)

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


class _DaskSubmit:
    """submit(fn, *args) -> a future (its result()) on a Dask client's workers."""

    def __init__(self, client):
        self.client = client

    def submit(self, fn, *args):
        """fn(*args) on a worker."""
        return self.client.submit(fn, *args, pure=False)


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


class SegmentedSolver:
    """Levenberg-Marquardt of ``problem``'s graph by segments (module docstring) on ``ex``."""

    def __init__(self, problem, ex, kind: str = "solve"):
        self.p, self.ex, self.kind = problem, ex, kind
        K = problem.segments
        keys = ex.map(task_keys, range(K), [kind] * K)
        self.st = Structure.of(keys)

    def _sub(self, values, s: int):
        return values.extract(self.st.interior[s] + self.st.shared[s])

    def _args(self, values, lam):
        K, st = self.p.segments, self.st
        return (range(K), [self.kind] * K, [self._sub(values, s) for s in range(K)], st.interior, st.shared,
                st.damped, [lam] * K)

    def optimize(self, values, max_iterations: int) -> SegmentedResult:
        """Levenberg-Marquardt from ``values`` (updated in place)."""
        K = self.p.segments
        lam = LAMBDA_INITIAL
        out = self.ex.map(task_reduce, *self._args(values, lam))
        reduced, error = [r for r, _ in out], float(sum(e for _, e in out))
        before, iters = error, 0
        while iters < max_iterations:
            M, N = chain(reduced, self.st.boundary)
            steps = shared_steps(M, N)
            del M, N
            # each segment only its boundary's steps (all of them to each was K x the data sent)
            mine = [{k: steps[k] for k in self.st.shared[s]} for s in range(K)]
            res = self.ex.map(task_step, *self._args(values, lam), mine, [lam / LAMBDA_FACTOR] * K)
            new_error = float(sum(e for _, e, _ in res))
            iters += 1
            if new_error < error:
                for new, _, _ in res:
                    values.update(new)
                reduced = [r for _, _, r in res]
                done = (error - new_error) < ABSOLUTE_TOL or (error - new_error) / max(error, 1e-300) < RELATIVE_TOL
                error, lam = new_error, lam / LAMBDA_FACTOR
                if done:
                    break
            else:
                lam *= LAMBDA_FACTOR
                if lam > LAMBDA_UPPER:
                    break
                out = self.ex.map(task_reduce, *self._args(values, lam))
                reduced = [r for r, _ in out]
        return SegmentedResult(values, before, error, iters)

    def marginals(self, values, keys: list) -> tuple[dict, dict]:
        """The whole graph's marginal covariances: (keyframe -> 9x9 GTSAM-tangent [pose,
        velocity], key -> covariance of ``keys``, keyframe -> why for those refused, the segments
        whose covariances are anchored: task_marginals)."""
        K = self.p.segments
        out = self.ex.map(task_reduce, *self._args(values, 0.0))
        M, N = chain([r for r, _ in out], self.st.boundary)
        subs = [values.extract(sorted(set(self.st.interior[s] + self.st.shared[s]) | set(M[s].keys)
                                      | set(N[s + 1].keys))) for s in range(K)]
        frames = [range(self.p.bounds[s], self.p.bounds[s + 1]) for s in range(K)]
        res = self.ex.map(task_marginals, range(K), [self.kind] * K, subs, M[:K], N[1:], frames,
                          [keys if s == 0 else [] for s in range(K)])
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

