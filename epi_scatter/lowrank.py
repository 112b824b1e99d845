"""Step 4: low-rank (SVD) tables of the visibility-free scattering kernel (docs/design.md §2).

Kernel, with ``u = gamma / (pi - beta)`` in [0, 1] (the normalised coordinate that makes the
triangular domain ``gamma < pi - beta`` a square; the naive (beta, gamma) domain is not low rank):

    k(beta, u) = rho(beta + gamma) * exp(-sigma_t D (sin beta + sin gamma) / sin(beta + gamma))

A ``K_beta x K_u`` grid is factored, ``M = U S V^T``, and rank r kept. The 1D tables are the
exact projections of the kernel on the kept singular vectors, sampled finely:
``A_m(beta) = sum_j k(beta, u_j) V_jm`` and ``G_m(u) = (1/s_m) Int_0^u sum_i U_im k(beta_i, u') du'``,
so that ``Int_ga^gb k dgamma ~ (pi - beta) sum_m A_m(beta) (G_m(u_b) - G_m(u_a))``.
Per colour channel when sigma_t is chromatic; one channel for a grey medium.

Skips (``build_tables`` arguments): ``u_range`` samples only the u range the visible points
need (``G`` then starts at ``u_min``); ``tolerance`` keeps, per channel, the smallest rank ``r_c <= rank`` that leaves every
beta row of the kernel grid within that relative L2 error (``kept_rank``); an unattenuated isotropic kernel (sigma_t D = 0) is exactly rank 1,
``A = 1 / (4 pi)``, ``G(u) = u``, and needs no SVD.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np
from threadpoolctl import ThreadpoolController

from .epipolar import sin_beta
from .scene import opaque

BETA_EPS = 1e-6   # radians kept away from beta = pi, where k is the 0/0 limit
BLAS = ThreadpoolController()   # found once (``threadpool_limits`` searches per call: 0.6 ms)


def phase_hg(cos_theta, g: float):
    """Henyey-Greenstein phase function of the deviation angle (1/sr); g = 0 is isotropic."""
    if g == 0:
        return cos_theta * 0.0 + 1.0 / (4 * math.pi)        # no power to take
    return (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * cos_theta) ** 1.5)


def kernel_terms(beta, gamma, sigma_t_D, g: float, sin_b=None) -> list:
    """Per channel ``sigma_t D`` (Dr.Jit, any float type): ``rho(theta) exp(-sigma_t D geo)``,
    ``theta = beta + gamma``, ``geo = (sin beta + sin gamma) / sin theta``; ``geo`` is +inf for
    points at infinity (``sin theta <= 0``, ``exp(...) = 0``: the limit 1 when ``sigma_t = 0``)
    and 1 at beta = gamma = 0; ``sin beta`` is ``epipolar.sin_beta`` (``sin_b``, when given)."""
    theta = beta + gamma
    s = dr.sin(theta)
    geo = dr.select(s > 0, ((sin_beta(beta) if sin_b is None else sin_b) + dr.sin(gamma)) / s,
                    dr.select(theta < 1.0, 1.0, dr.inf))
    rho = phase_hg(dr.cos(theta), g)
    return [rho if st == 0 else rho * dr.exp(opaque(-st, type(geo)) * geo) for st in sigma_t_D]


def kernel(beta, u, sigma_t_D, g: float):
    """k(beta, u) of the module docstring (numpy in and out, float64, broadcasting;
    ``kernel_terms`` in Dr.Jit's Float64): one array per ``sigma_t_D`` when that is a sequence."""
    beta, u = np.broadcast_arrays(np.minimum(np.asarray(beta, np.float64), math.pi - BETA_EPS),
                                  np.asarray(u, np.float64))
    b = mi.Float64(beta.ravel())
    many = np.ndim(sigma_t_D) > 0
    k = kernel_terms(b, mi.Float64(u.ravel()) * (dr.pi - b), np.atleast_1d(sigma_t_D), g)
    dr.eval(k)
    out = [np.asarray(v).reshape(beta.shape) for v in k]
    return out if many else out[0]


def kernel_samples(sigma_t_D, g: float, beta_range, u_range, grid, fine: int):
    """The kernel (Float64, one launch: float32 loses sin(beta + gamma) near pi) on the SVD
    grid, ``beta_i`` from end to end and ``u_j`` at the ``grid[1]`` cell centres, and along the
    fine table axes: ``rows`` at ``fine`` betas x ``u_j``, ``cols`` at ``beta_i`` x ``fine`` u
    from end to end. numpy ``(grid, rows, cols)``, each ``(C, n_beta, n_u)``."""
    (b_lo, b_hi), (u_lo, u_hi), (kb, ku) = beta_range, u_range, grid
    shapes = ((kb, ku, 0.5), (fine, ku, 0.5), (kb, fine, 0.0))
    out, T = [], mi.Float64
    for nb, nu, at in shapes:
        row = opaque(b_lo, T) + T(dr.arange(mi.UInt32, nb)) * opaque((b_hi - b_lo) / (nb - 1), T)
        row = dr.minimum(row, math.pi - BETA_EPS)
        row = (row, sin_beta(row))           # per beta row, read by its nu samples
        dr.eval(row)
        i = dr.arange(mi.UInt32, nb * nu)
        beta, sin_b = (dr.gather(T, v, i // nu) for v in row)
        u = opaque(u_lo, T) + (T(i % nu) + at) * opaque((u_hi - u_lo) / (nu - 1 + 2 * at), T)
        out.append(kernel_terms(beta, u * (dr.pi - beta), sigma_t_D, g, sin_b))
    dr.eval(out)
    return tuple(np.array([np.asarray(v, np.float64).reshape(nb, nu) for v in k])
                 for k, (nb, nu, _) in zip(out, shapes))


@dataclass
class LowRankTables:
    """Tables for ``C`` channels and rank ``r`` (numpy float64)."""
    A: np.ndarray              # (C, r, n_beta): A_m(beta) on beta0 + i * dbeta
    G: np.ndarray              # (C, r, n_u): G_m(u) on u = u_min + (u_max - u_min) j / (n_u - 1)
    singular_values: np.ndarray  # (C, K) all singular values of the grid, descending
    ranks: tuple               # kept rank per channel (A, G are zero beyond it)
    beta0: float
    dbeta: float
    u_min: float = 0.0         # the tables cover u in [u_min, u_max]
    u_max: float = 1.0
    exact: str | None = None   # why the tables are exact without an SVD (closed form), if so

    @property
    def channels(self) -> int:
        return self.A.shape[0]

    @property
    def rank(self) -> int:
        """Columns of A and G (the largest channel rank)."""
        return self.A.shape[1]


def kept_rank(M: np.ndarray, U: np.ndarray, s: np.ndarray, Vt: np.ndarray, rank: int,
              tolerance: float) -> int:
    """Smallest r <= rank whose rank-r factorisation leaves every beta row of the grid ``M``
    within ``tolerance``: ``max_i |M_i - (U_r S_r V_r^T)_i| / |M_i| <= tolerance`` (else rank)."""
    norms = np.maximum(np.linalg.norm(M, axis=1), 1e-300)
    approx = np.zeros_like(M)
    for r in range(1, rank):
        approx += s[r - 1] * np.outer(U[:, r - 1], Vt[r - 1])
        if np.max(np.linalg.norm(M - approx, axis=1) / norms) <= tolerance:
            return r
    return rank


@BLAS.wrap(limits=1, user_api="blas")   # threads on 64x64 only fight Dr.Jit's pool
def build_tables(sigma_t, D: float, g: float, beta_range, grid=(64, 64), rank: int = 4,
                 fine=1024, tolerance: float = 0.0, u_range=(0.0, 1.0)) -> LowRankTables:
    """SVD tables over ``beta_range`` x ``u_range`` for each distinct channel of ``sigma_t``
    (see module; ``tolerance = 0`` keeps ``rank`` in every channel)."""
    kb, ku = grid
    if not 1 <= rank <= min(kb, ku):
        raise ValueError(f"rank must be in 1..{min(kb, ku)} (the kernel grid size), got {rank}")
    u_min, u_max = (float(v) for v in u_range)
    if not 0.0 <= u_min < u_max <= 1.0:
        raise ValueError(f"u_range must satisfy 0 <= u_min < u_max <= 1, got {tuple(u_range)}")
    b_lo, b_hi = beta_range
    dbeta = (b_hi - b_lo) / (fine - 1)
    sigma_t = np.asarray(sigma_t, np.float64)
    channels = sigma_t[:1] if np.all(sigma_t == sigma_t[0]) else sigma_t
    u_f = np.linspace(u_min, u_max, fine)
    if g == 0 and np.all(channels * D == 0):
        A = np.full((1, 1, fine), 1.0 / (4.0 * math.pi))
        s = np.full((1, 1), math.sqrt(kb * ku) / (4.0 * math.pi))   # the constant grid's one
        return LowRankTables(A, u_f[None, None, :].copy(), s, (1,), b_lo, dbeta, u_min, u_max,
                             "sigma_t D = 0 and isotropic phase: k = 1 / (4 pi)")
    grid, rows, cols = kernel_samples(channels * D, g, beta_range, (u_min, u_max), grid, fine)
    A, G, S, ranks = [], [], [], []
    for c in range(len(channels)):
        M = grid[c]
        Um, s, Vt = np.linalg.svd(M, full_matrices=False)
        r = kept_rank(M, Um, s, Vt, rank, tolerance)
        s_kept = np.where(s[:r] > s[0] * 1e-12, s[:r], np.inf)   # drop null directions
        a = np.zeros((rank, fine))
        a[:r] = (rows[c] @ Vt[:r].T).T
        b = cols[c].T @ Um[:, :r] / s_kept
        inc = 0.5 * (b[1:] + b[:-1]) * np.diff(u_f)[:, None]
        gm = np.zeros((rank, fine))
        gm[:r] = np.vstack([np.zeros((1, r)), np.cumsum(inc, axis=0)]).T
        A.append(a), G.append(gm), S.append(s), ranks.append(r)
    top = max(ranks)
    return LowRankTables(np.array(A)[:, :top], np.array(G)[:, :top], np.array(S), tuple(ranks),
                         b_lo, dbeta, u_min, u_max)
