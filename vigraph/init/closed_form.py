"""Martinelli's closed-form solution and its solution branches.

Given the reduced normal equations N theta = n over theta = [V0, g, (b_A)] (features
eliminated, see linear_system.py), with D the Jacobi scaling and rank counted on D N D:

(a) g unknown, full rank: theta = N^-1 n (the pseudo-inverse solution of Gamma x = beta);
    |g| is reported as a check of the data.
(b) g known, rank deficient by one (RR-7530 eq. 15 / 31; e.g. n_obs = 3 with N_f >= 2):
    theta = theta_p + lambda v with v the null vector; |g_p + lambda v_g| = |g| is a
    quadratic in lambda, whose two roots are the two candidate solutions (disambiguated by
    cheirality; when both survive the window is 'ambiguous').
(c) g known, full rank: least squares under |g| = G with a Lagrange multiplier (eq. 16).
    Eliminating y = [V0, b_A] leaves  min g^T Q g - 2 q^T g  s.t. |g| = G, whose optimum is
    g = (Q - lambda I)^-1 q with lambda < sigma_min(Q) the root of the secular equation
    sum_k qt_k^2 / (sigma_k - lambda)^2 = G^2 (qt = U^T q, Q = U diag(sigma) U^T); in the
    "hard case" (qt_min = 0 and the sum at sigma_min below G^2) lambda = sigma_min and the
    eigenvector u_min is added with the length that restores |g| = G (two signs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

G_SLICE = slice(3, 6)


@dataclass(frozen=True)
class Candidate:
    """One solution of the linear system: theta = [V0, g_B0, b_A] (the reduced unknowns), the
    branch that gave it ('a', 'b', 'c') and a note."""
    theta: np.ndarray
    branch: str
    note: str = ""


@dataclass(frozen=True)
class Spectrum:
    """Eigen-analysis of the Jacobi-scaled reduced matrix."""

    D: np.ndarray       # scaling (p,)
    s: np.ndarray       # eigenvalues ascending
    V: np.ndarray       # eigenvectors (columns)
    rank: int
    condition: float


def spectrum(N: np.ndarray, rank_tol: float) -> Spectrum:
    """Eigen-analysis of the Jacobi-scaled reduced matrix N (its rank at the relative tolerance
    ``rank_tol`` and its condition number)."""
    d = np.sqrt(np.clip(np.diag(N), 0, None))
    D = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 0.0)
    s, V = np.linalg.eigh(D[:, None] * N * D[None, :])
    smax = max(s[-1], 1e-300)
    rank = int(np.sum(s > rank_tol * smax))
    cond = float(smax / s[0]) if s[0] > 0 else float("inf")
    return Spectrum(D, s, V, rank, cond)


def solve_unknown_gravity(N: np.ndarray, n: np.ndarray) -> Candidate:
    """Branch (a)."""
    return Candidate(np.linalg.solve(N, n), "a")


def solve_null_space(N: np.ndarray, n: np.ndarray, sp: Spectrum, G: float) -> list[Candidate]:
    """Branch (b): the particular (minimum-norm, scaled) solution plus lambda times the null
    vector, lambda from |g(lambda)| = G."""
    D, s, V = sp.D, sp.s, sp.V
    inv = np.where(np.arange(len(s)) > 0, 1.0 / np.where(s > 0, s, 1.0), 0.0)
    theta_p = D * (V @ (inv * (V.T @ (D * n))))
    v = D * V[:, 0]
    gp, vg = theta_p[G_SLICE], v[G_SLICE]
    a = vg @ vg
    if a < 1e-24 * max(v @ v, 1e-300):
        return []  # the null direction leaves g fixed: |g| cannot resolve it
    b = 2 * gp @ vg
    c = gp @ gp - G * G
    disc = b * b - 4 * a * c
    if disc < 0:  # noise: no exact root; the closest |g| to G
        lam = -b / (2 * a)
        return [Candidate(theta_p + lam * v, "b", "no real root of |g(lambda)| = g: closest taken")]
    r = np.sqrt(disc)
    roots = sorted({(-b - r) / (2 * a), (-b + r) / (2 * a)})
    return [Candidate(theta_p + lam * v, "b") for lam in roots]


def solve_constrained(N: np.ndarray, n: np.ndarray, G: float) -> list[Candidate]:
    """Branch (c): min theta^T N theta - 2 n^T theta subject to |theta_g| = G."""
    p = len(n)
    gi = np.arange(3, 6)
    yi = np.setdiff1d(np.arange(p), gi)
    Nyy, Nyg, Ngg = N[np.ix_(yi, yi)], N[np.ix_(yi, gi)], N[np.ix_(gi, gi)]
    ny, ng = n[yi], n[gi]
    X = np.linalg.solve(Nyy, np.column_stack([Nyg, ny]))
    Q = Ngg - Nyg.T @ X[:, :3]
    q = ng - Nyg.T @ X[:, 3]
    Q = 0.5 * (Q + Q.T)
    sig, U = np.linalg.eigh(Q)
    qt = U.T @ q
    gs = [(U @ g, note) for g, note in _secular(sig, qt, G)]
    out = []
    for g, note in gs:
        y = X[:, 3] - X[:, :3] @ g
        theta = np.empty(p)
        theta[gi] = g
        theta[yi] = y
        out.append(Candidate(theta, "c", note))
    return out


def _secular(sig: np.ndarray, qt: np.ndarray, G: float) -> list[tuple[np.ndarray, str]]:
    """Solutions g, in the eigenbasis of Q, of the equality-constrained problem (docstring)."""
    qn = np.linalg.norm(qt)
    s0 = sig[0]
    tiny = 1e-12 * max(qn, 1e-300)
    low = np.abs(sig - s0) <= 1e-12 * max(abs(sig[-1]), 1e-300)  # the eigenspace of s0
    if np.linalg.norm(qt[low]) <= tiny:
        rest = ~low
        g_rest = np.zeros(3)
        g_rest[rest] = qt[rest] / (sig[rest] - s0)
        phi0 = g_rest @ g_rest
        if phi0 <= G * G:  # hard case
            t = np.sqrt(G * G - phi0)
            e = np.zeros(3)
            e[np.flatnonzero(low)[0]] = 1.0
            return [(g_rest + t * e, "hard case of the Lagrange problem: two solutions"),
                    (g_rest - t * e, "hard case of the Lagrange problem: two solutions")]
    # lambda in [s0 - |q|/G, s0 - |qt_0|/G): phi(lambda) - G^2 changes sign there
    def f(lam):
        return np.sum((qt / (sig - lam)) ** 2) - G * G
    lo = s0 - qn / G - 1e-12 * (abs(s0) + 1.0)
    hi = s0 - max(np.linalg.norm(qt[low]), tiny) / G
    if hi <= lo:
        hi = s0 - 1e-15 * (abs(s0) + 1.0)
    while f(lo) > 0:  # safety: widen the bracket
        lo = s0 - 2 * (s0 - lo) - 1.0
    if f(hi) < 0:
        hi = s0 - (s0 - hi) * 1e-6
    lam = brentq(f, lo, hi, xtol=1e-300, rtol=4 * np.finfo(float).eps, maxiter=500)
    g = qt / (sig - lam)
    g *= G / np.linalg.norm(g)  # remove the root-finding residue
    return [(g, "")]


def solve_ratio(T: np.ndarray, D: np.ndarray, w: np.ndarray, prior: tuple | None = None) -> tuple[np.ndarray, float]:
    """The ratio solve (docs/closed_form.md, "Bias of the algebraic residual"): x~ = [x, 1]
    minimising sum_i w_i^2 |T_i x~|^2 / sum_i w_i^2 (D_i x~)^2 - the squared tangent residuals
    over the squared depths along the measured rays, both weighted per observation by w_i -
    i.e. the generalised eigenvector of (M, B) = (sum w^2 T^T T (+ the prior's rows), sum
    w^2 D^T D) with the smallest eigenvalue, scaled to a last component of 1. T (m, 2, q),
    D (m, q), w (m,); ``prior`` (rows (k, q), noise-free) stacked under the tangent rows.
    Returns (x (q - 1,), the eigenvalue: about 2 sigma^2 when the noise model holds).

    Computed without forming M and B (their reduction to a standard eigenproblem amplified
    round-off by ||M|| ||B^-1|| / gap, ~1e9 here, since B is singular): the columns without
    depth (gravity, b_A) are eliminated by projecting the tangent rows off them (their least
    squares given the rest); the remaining quotient |Ty y|^2 / |Dy y|^2 is a generalised SVD,
    taken from R of the QR of [Ty; Dy]: with Q2 = Dy R^-1, the minimiser is y = R^-1 u for u
    the top eigenvector of Q2^T Q2 (eigenvalue c^2; the quotient is (1 - c^2) / c^2). The
    error is then the data's (noise-free: the integration's), whatever the BLAS."""
    from scipy.linalg import eigh, qr, solve_triangular
    Tw = (T * w[:, None, None]).reshape(-1, T.shape[-1])
    if prior is not None:
        Tw = np.vstack([Tw, prior])
    Dw = D * w[:, None]
    z = ~np.any(Dw != 0, axis=0)  # no depth: determined by the tangent rows alone
    y = ~z
    Ty, Dy = Tw[:, y], Dw[:, y]
    if z.any():
        Qz, _ = np.linalg.qr(Tw[:, z])
        Ty = Ty - Qz @ (Qz.T @ Ty)
    scale = np.sqrt(np.einsum("ij,ij->j", Ty, Ty) + np.einsum("ij,ij->j", Dy, Dy))  # Jacobi scaling
    if np.any(scale <= 0):
        raise np.linalg.LinAlgError("a column of the ratio solve has no rows")
    n = len(scale)
    R = qr(np.vstack([Ty, Dy]) / scale, mode="r", overwrite_a=True, check_finite=False)[0][:n]
    if np.min(np.abs(np.diag(R))) <= 1e-13 * np.max(np.abs(np.diag(R))):
        raise np.linalg.LinAlgError("the ratio solve's rows are rank deficient")
    Q2 = solve_triangular(R, (Dy / scale).T, trans="T", check_finite=False).T
    c2, U = eigh(Q2.T @ Q2, subset_by_index=[n - 1, n - 1], check_finite=False)
    v = np.empty(T.shape[-1])
    v[y] = solve_triangular(R, U[:, 0], check_finite=False) / scale
    if z.any():
        v[z] = -np.linalg.lstsq(Tw[:, z], Tw[:, y] @ v[y], rcond=None)[0]
    if abs(v[-1]) < 1e-12 * np.linalg.norm(v):
        raise np.linalg.LinAlgError("the ratio solve's eigenvector has no constant term")
    c2 = float(np.clip(c2[0], np.finfo(float).tiny, 1.0))
    return v[:-1] / v[-1], (1.0 - c2) / c2
