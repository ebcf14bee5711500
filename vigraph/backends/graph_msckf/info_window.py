"""A sliding window of linear(ised) factors: the filter form of a factor graph, square-root
information (as GTSAM's QR elimination), numpy/scipy only. Both graph-msckf variants use it:
the EKF's models (model.py) and the smoother's factors (smoother_factors.py).

The window holds the variables' error states delta (ordered blocks, one per key) and the sum of
the linear factors added so far, ||A delta - b||^2, each linearised ONCE, at the estimate of the
time it was added, and never again, kept as the upper-triangular square root

    ||R delta - d||^2 + const,   R^T R = L (the information),  R^T d = eta.

Adding a factor re-triangularises [R d; A b] by QR. Solving gives delta* = R^-1 d (the
Gauss-Newton step of the linearised graph = the Kalman update); the estimate moves by delta*
and the window is re-centred there (d <- d - R delta* = 0), R unchanged (the EKF's reset, with
an identity Jacobian). Marginalising variables m is QR with their columns first,

    [R_m | R_r | d] -> [[T_mm, T_mr, d_m], [0, T_rr, d_r]]  ->  keep (T_rr, d_r),

the square-root form of the Schur complement L_rr - L_rm L_mm^-1 L_mr (and of dropping rows and
columns of the covariance). The window's covariance is R^-1 R^-T. Square roots keep the
condition number at sqrt(cond(L)): propagation factors weighted by Q_d^-1 (up to 1e11) would
lose six digits in the normal equations.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_triangular


def information_sqrt(info: np.ndarray, vec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A, b) with A^T A = info and A^T b = vec for a PSD information (a smart factor's Schur
    complement has rank 2 m - 3 on 6 m columns): the rank-revealing (pivoted) Cholesky factor
    P^T info P = U^T U (LAPACK dpstrf), null directions dropped."""
    from scipy.linalg.lapack import dpstrf
    c, piv, rank, info_ = dpstrf(0.5 * (info + info.T), lower=0, tol=-1.0)
    if info_ < 0:
        raise np.linalg.LinAlgError(f"dpstrf failed ({info_})")
    piv = piv - 1
    U = np.triu(c)[:rank]
    A = np.zeros((rank, len(vec)))
    A[:, piv] = U
    b = solve_triangular(U[:, :rank].T, vec[piv][:rank], lower=True, check_finite=False)
    return A, b


class InfoWindow:
    """Variables (hashable keys with dimensions, in order) and the square root (R, d) of the
    information of the linear factors on them (module docstring)."""

    def __init__(self):
        self.keys: list = []
        self.dims: dict = {}
        self.R = np.zeros((0, 0))
        self.d = np.zeros(0)

    # -- layout ---------------------------------------------------------------------------
    def _offsets(self) -> dict:
        out, o = {}, 0
        for k in self.keys:
            out[k] = o
            o += self.dims[k]
        return out

    def index(self, keys) -> np.ndarray:
        """Positions of the variables ``keys`` in the window's vector (concatenated)."""
        off = self._offsets()
        if not keys:
            return np.zeros(0, int)
        return np.concatenate([np.arange(off[k], off[k] + self.dims[k]) for k in keys])

    @property
    def n(self) -> int:
        """Total dimension of the variables."""
        return len(self.d)

    def add_variable(self, key, dim: int):
        """A new variable without information (a factor must constrain it before a solve)."""
        if key in self.dims:
            raise KeyError(f"variable {key} is already in the window")
        self.keys.append(key)
        self.dims[key] = dim
        n = self.n
        R = np.zeros((n + dim, n + dim))
        R[:n, :n] = self.R
        self.R = R
        self.d = np.concatenate([self.d, np.zeros(dim)])

    # -- factors ----------------------------------------------------------------------------
    def add_jacobian(self, keys, A: np.ndarray, b: np.ndarray, sigma: float = 1.0):
        """||A delta_keys - b||^2 / sigma^2 (A's columns in the keys' order)."""
        self.add_jacobians([(keys, A / sigma, b / sigma)])

    def add_jacobians(self, factors):
        """Several factors [(keys, A, b)] (whitened) in one re-triangularisation."""
        if not factors:
            return
        blocks = []
        for keys, A, b in factors:
            Af = np.zeros((len(b), self.n + 1))
            Af[:, self.index(keys)] = A
            Af[:, -1] = b
            blocks.append(Af)
        self._triangularise(np.vstack([np.column_stack([self.R, self.d])] + blocks))

    def _triangularise(self, Ab: np.ndarray):
        n = self.n
        r = np.linalg.qr(Ab, mode="r")
        out = np.zeros((n, n + 1))
        out[:min(n, r.shape[0])] = r[:n]
        self.R, self.d = out[:, :n], out[:, n]

    # -- solve, covariance, marginalise -------------------------------------------------------
    def solve(self) -> dict:
        """delta* = R^-1 d per key; the window is re-centred there."""
        delta = solve_triangular(self.R, self.d, check_finite=False)
        self.d = np.zeros_like(self.d)
        off = self._offsets()
        return {k: delta[off[k]:off[k] + self.dims[k]] for k in self.keys}

    def covariance(self, keys=None) -> np.ndarray:
        """The window's covariance (or its block for ``keys``): R^-1 R^-T; for the trailing
        variables only their own block of R is needed, (R_22^T R_22)^-1."""
        if keys is not None and list(keys) == self.keys[len(self.keys) - len(keys):]:
            k = sum(self.dims[key] for key in keys)
            Ri = solve_triangular(self.R[-k:, -k:], np.eye(k), check_finite=False)
            return Ri @ Ri.T
        return self._covariance(keys)

    def _covariance(self, keys=None) -> np.ndarray:
        Ri = solve_triangular(self.R, np.eye(self.n), check_finite=False)
        C = Ri @ Ri.T
        if keys is None:
            return C
        idx = self.index(keys)
        return C[np.ix_(idx, idx)]

    def marginalize(self, keys):
        """Eliminate ``keys`` (QR with their columns first) and keep the rest's square root."""
        keys = [k for k in keys if k in self.dims]
        if not keys:
            return
        m = self.index(keys)
        keep = np.setdiff1d(np.arange(self.n), m)
        Ab = np.column_stack([self.R[:, m], self.R[:, keep], self.d])
        r = np.linalg.qr(Ab, mode="r")
        k = len(m)
        n_r = len(keep)
        out = np.zeros((n_r, n_r + 1))
        rows = r[k:k + n_r, k:]
        out[:len(rows)] = rows
        self.R, self.d = out[:, :n_r], out[:, n_r]
        for key in keys:
            self.keys.remove(key)
            del self.dims[key]

    def substitute(self, key, T: np.ndarray, new_keys=None, new_dims=None):
        """Change of variables delta_key = T delta_new (T square, invertible), the new vector
        optionally split into ``new_keys`` of ``new_dims``; re-triangularised."""
        idx = self.index([key])
        R = self.R.copy()
        R[:, idx] = R[:, idx] @ T
        if new_keys is not None:
            i = self.keys.index(key)
            self.keys[i:i + 1] = list(new_keys)
            del self.dims[key]
            for nk, dm in zip(new_keys, new_dims):
                self.dims[nk] = dm
        self._triangularise(np.column_stack([R, self.d]))
