"""Step 4: low-rank (SVD) tables of the visibility-free scattering kernel (docs/design.md §2).

Kernel, with ``u = gamma / (pi - beta)`` in [0, 1] (the normalised coordinate that makes the
triangular domain ``gamma < pi - beta`` a square; the naive (beta, gamma) domain is not low rank):

    k(beta, u) = rho(beta + gamma) * exp(-sigma_t D (sin beta + sin gamma) / sin(beta + gamma))

A ``K_beta x K_u`` grid is factored, ``M = U S V^T``, and rank r kept. The 1D tables are the
exact projections of the kernel on the kept singular vectors, sampled finely:
``A_m(beta) = sum_j k(beta, u_j) V_jm`` and ``G_m(u) = (1/s_m) Int_0^u sum_i U_im k(beta_i, u') du'``
(trapezoid rule; the last cell before u = 1 by ``last_cell``), so that ``Int_ga^gb k dgamma ~ (pi - beta) sum_m A_m(beta) (G_m(u_b) - G_m(u_a))``.
Per colour channel when sigma_t is chromatic; one channel for a grey medium.

Skips (``build_tables`` arguments): ``u_range`` samples only the u range the visible points
need (``G`` then starts at ``u_min``); ``tolerance`` keeps, per channel, the smallest rank ``r_c <= rank`` that leaves every
beta row of the kernel grid within that relative L2 error (``kept_rank``); an unattenuated isotropic kernel (sigma_t D = 0) is exactly rank 1,
``A = 1 / (4 pi)``, ``G(u) = u``, and needs no SVD.

Phase peak (``peak_grid``, docs/design.md §2): HG with ``1 - |g|`` small concentrates rho within
``s = max(1 - |g|, distance of the domain to the peak)`` of theta = 0 (g > 0: the corner
beta = u = 0) or theta = pi (g < 0: beta = pi, u = 1). An axis whose uniform grid does not
resolve the peak is warped (``Warp``: dense at the peak end; ``peak_grid`` says when); where rho
varies by more than ``PEAK_CONTRAST`` over the domain, the grid holds cell integrals
``k(beta_i, u_j) du_j`` and each beta row is normalised, so that the rank-r fit is relative per
row (per pixel) instead of being spent on the bright rows alone.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace

import drjit as dr
import mitsuba as mi
import numpy as np
from threadpoolctl import ThreadpoolController

from .epipolar import sin_beta
from .scene import opaque

BETA_EPS = 1e-6   # radians kept away from beta = pi, where k is the 0/0 limit
PEAK_CONTRAST = 1e3   # rho's max / min over the domain above which grid rows are normalised
PEAK_CELL = 0.5   # the u grid resolves the peak when its cell there is <= this x its scale
PEAK_ROW_ERROR = 0.1   # largest row error of a normalised grid's rank-r fit taken as good;
                       # `epi-scatter accuracy --scenes forward_fog backward_fog --rank r`:
                       # within both thresholds forward_fog r = 4 (row error 0.065),
                       # backward_fog r = 3, 4 (0.040, 0.0094); over FLIP 0.02 forward_fog
                       # r = 3 (0.18, FLIP 0.029), backward_fog r = 2 (0.17, FLIP 0.035)
NEWTON_STEPS = 8   # Warp.values: Newton steps of the inverse (measured: to 2e-15 in x within 6)
PEAK_EPS = 0.25   # a warped axis is dense within this x s of the peak (theta)
KERNEL_FLOOR = 1e-250   # a grid below this is 0: LAPACK fails on subnormal grids, and the
                        # in-scatter (kernel x sigma_s I / (D sin beta)) is 0 in float32
BLAS = ThreadpoolController()   # found once (``threadpool_limits`` searches per call: 0.6 ms)


def phase_hg(cos_theta, g: float):
    """Henyey-Greenstein phase function of the deviation angle (1/sr); g = 0 is isotropic."""
    if g == 0:
        return cos_theta * 0.0 + 1.0 / (4 * math.pi)        # no power to take
    return (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * cos_theta) ** 1.5)


def kernel_terms(beta, gamma, sigma_t_D, g: float, sin_b=None, shift=None) -> list:
    """Per channel ``sigma_t D`` (Dr.Jit, any float type): ``rho(theta) exp(-sigma_t D geo)``,
    ``theta = beta + gamma``, ``geo = (sin beta + sin gamma) / sin theta`` (``(t + d_l) /
    D``); ``geo`` is +inf for points at infinity (``sin theta <= 0``, ``exp(...) = 0``: the
    limit 1 when ``sigma_t = 0``) and 1 at beta = gamma = 0; ``sin beta`` is
    ``epipolar.sin_beta`` (``sin_b``, when given). ``shift = (s / D, d_l(s) / D)``
    (``Start.row``): ``geo`` becomes ``max(geo - s / D, d_l(s) / D)``, the view attenuation
    counted from ``s``; the max changes no point at ``t >= s`` (``d_l(s) <= t - s + d_l(t)``)
    and keeps a row whose visible part is shorter than its span (``Start.row``'s floor) at
    its value at ``s``."""
    theta = beta + gamma
    s = dr.sin(theta)
    geo = dr.select(s > 0, ((sin_beta(beta) if sin_b is None else sin_b) + dr.sin(gamma)) / s,
                    dr.select(theta < 1.0, 1.0, dr.inf))
    if shift is not None:
        geo = dr.maximum(geo - shift[0], shift[1])
    rho = phase_hg(dr.cos(theta), g)
    return [rho if st == 0 else rho * dr.exp(opaque(-st, type(geo)) * geo) for st in sigma_t_D]


@dataclass(frozen=True)
class Start:
    """Where the tables' rows start (docs/design.md §2, "Rows from the rays' start"): a lower
    bound ``s(beta)`` (world units) of the distance from the camera at which every view ray at
    angle beta from the light axis starts, ``s = max(near / cos(beta - beta_f), floor)``.
    Mitsuba's camera rays ``w`` start on the near-clip plane, at ``near / (w . f)``, and the
    angle between ``w`` and the camera's forward axis ``f`` is at least ``|beta - beta_f|``
    (``beta_f`` = ``forward``, the angle between ``f`` and the light axis), so ``s`` bounds it,
    exactly for the rays in the plane of ``f`` and the light axis (every ray when the light is
    on that axis); ``floor`` bounds a fog volume's entry (the camera's distance to it; 0
    inside). Row beta covers ``u`` in ``[u_s(beta), u_max]``, ``u_s = gamma(beta, s) / (pi -
    beta)``, read in ``v = (u - u_s) / (u_max - u_s)``, and holds ``k exp(sigma_t s)``: the view
    attenuation counted from ``s`` instead of the camera, so that the table error is relative
    to what the rows' visible parts hold; the render multiplies by ``exp(sigma_t (start -
    s))`` (``pipeline._near_clip``), not by ``exp(sigma_t start)``."""
    near: float
    forward: float
    floor: float
    D: float
    u_max: float = 1.0

    def distance(self, beta):
        """``s(beta)`` (Dr.Jit, any float type; opaque scalars)."""
        T = type(beta)
        c = dr.maximum(dr.cos(beta - opaque(self.forward, T)), 1e-6)
        return dr.maximum(opaque(self.near, T) / c, opaque(self.floor, T))

    def row(self, beta):
        """``(u_s(beta), u_max - u_s(beta))`` of the rows (Dr.Jit, any float type); the span is
        at least ``1e-6 u_max`` (a row with no visible ray, and beta = 0 with the light
        nearer than s, where every visible point has u = 1)."""
        T, t = type(beta), self.distance(beta)      # epipolar.gamma_at, in beta's type
        gamma = dr.atan2(t * sin_beta(beta), (opaque(self.D, T) - t)
                         + 2.0 * t * dr.square(dr.sin(0.5 * beta)))
        u_s = gamma / dr.maximum(dr.pi - beta, 1e-7)
        span = dr.maximum(opaque(self.u_max, T) - u_s, 1e-6 * self.u_max)
        return opaque(self.u_max, T) - span, span

    def shift(self, beta):
        """``(s / D, d_l(s) / D)`` of ``kernel_terms`` (Dr.Jit, any float type), ``d_l(s) =
        |s w - D a|`` the distance from the light to the rays' start."""
        r = self.distance(beta) * (1.0 / self.D)
        return r, dr.sqrt(dr.maximum(dr.fma(r, r - 2.0 * dr.cos(beta), 1.0), 0.0))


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


@dataclass(frozen=True)
class Warp:
    """Table coordinate ``x`` in [0, 1] of an axis value ``v`` in ``[lo, hi]``, dense at the
    peak end (``hi`` when ``at_hi``, else ``lo``): with ``d = |v - end|``, ``span = hi - lo``,
    ``x = (d / span + ln(1 + d / eps) / ln(1 + span / eps)) / 2`` (``1 - x`` at ``hi``). Half
    the samples are spaced uniformly, half logarithmically: ``n`` samples are at most
    ``2 span / n`` apart and ``2 eps ln(1 + span / eps) / n`` at the peak."""
    lo: float
    hi: float
    eps: float
    at_hi: bool

    def coordinate(self, v):
        """``x(v)`` (numpy)."""
        span = self.hi - self.lo
        d = np.maximum(self.hi - v if self.at_hi else v - self.lo, 0.0)
        x = 0.5 * (d / span + np.log1p(d / self.eps) / math.log1p(span / self.eps))
        return 1.0 - x if self.at_hi else x

    def values(self, x) -> np.ndarray:
        """``v(x)`` (numpy float64): the inverse by Newton's method from ``d_0 = min(2 x span,
        eps (exp(2 x L) - 1))``, above the root (each half of x alone reaches x there); x is
        concave in d, so after the first step the iterates rise to the root."""
        x = np.asarray(x, np.float64)
        want = 1.0 - x if self.at_hi else x
        span, eps = self.hi - self.lo, self.eps
        L = math.log1p(span / eps)
        d = np.minimum(2 * want * span, eps * np.expm1(np.minimum(2 * want * L, 700.0)))
        for _ in range(NEWTON_STEPS):
            f = 0.5 * (d / span + np.log1p(d / eps) / L) - want
            d = np.clip(d - f / (0.5 * (1.0 / span + 1.0 / ((eps + d) * L))), 0.0, span)
        return self.hi - d if self.at_hi else self.lo + d

    @functools.lru_cache(maxsize=32)
    def samples(self, n: int, at: float = 0.0) -> np.ndarray:
        """``v`` at ``x = (j + at) / (n - 1 + 2 at)``, j < n: end to end (``at = 0``) or at
        the centres of n cells (0.5); computed once per warp (read-only)."""
        v = self.values((np.arange(n) + at) / (n - 1 + 2 * at))
        v.flags.writeable = False
        return v

    def index(self, v, n: int):
        """``(n - 1) x(v)`` (Dr.Jit Float): the sample coordinate of ``v`` in an ``n``-sample
        table, one log per lookup; the scalars are opaque (``scene.opaque``)."""
        span = self.hi - self.lo
        d = dr.maximum((opaque(self.hi) - v) if self.at_hi else (v - opaque(self.lo)), 0.0)
        a, b = (opaque(0.5 * (n - 1) / span), opaque(0.5 * (n - 1) / math.log1p(span / self.eps)))
        x = dr.fma(a, d, b * dr.log(dr.fma(d, opaque(1.0 / self.eps), 1.0)))
        return (n - 1.0) - x if self.at_hi else x


@dataclass(frozen=True)
class PeakGrid:
    """How the kernel grid meets the phase peak (``peak_grid``): the warps of the beta and u
    axes (None: uniform), whether the rows are normalised, and the figures: ``width`` =
    1 - |g|, ``scale`` s (rad of theta), ``cell`` the grid cell at the peak of the axis that
    is nearer its ``limit`` (both rad of theta); ``resolved`` when ``cell <= limit``."""
    beta: Warp | None = None
    u: Warp | None = None
    normalise: bool = False
    width: float = 1.0
    scale: float = math.pi
    cell: float = 0.0
    limit: float = math.pi

    @property
    def resolved(self) -> bool:
        return self.cell <= self.limit


def peak_grid(g: float, beta_range, u_range, grid) -> PeakGrid:
    """The grid for HG ``g`` over ``beta_range`` x ``u_range`` (``grid`` = (K_beta, K_u)); see
    the module docstring. theta = beta + u (pi - beta) runs over ``[theta_lo, theta_hi]``;
    forward (g > 0) the peak side is beta_lo, u_lo (``s = max(1 - g, theta_lo)``, u scale
    ``s / (pi - beta_lo)``), backward beta_hi, u_hi (``s = max(1 + g, pi - beta_hi)``, u scale
    ``max(1 + g, (1 - u_hi) (pi - beta_lo)) / (pi - beta_lo)``). The u grid resolves the peak
    when its cell there is at most ``PEAK_CELL`` x the u scale; the beta grid when its cell is
    at most ``s`` (its rows only choose the basis: A is the kernel's projection at the table's
    own, finer, betas). An axis that does not is warped, dense within ``PEAK_EPS`` x its scale
    of the peak; ``cell`` and ``limit`` (theta) are those of the axis nearer its limit, on the
    grid used."""
    (b_lo, b_hi), (u_lo, u_hi), (kb, ku) = beta_range, u_range, grid
    b_hi = min(b_hi, math.pi - BETA_EPS)
    if g == 0 or b_hi <= b_lo:
        return PeakGrid()
    w, wide, forward = 1.0 - abs(g), math.pi - b_lo, g > 0
    theta = (b_lo + u_lo * wide, b_hi + u_hi * (math.pi - b_hi))
    rho = phase_hg(np.cos(np.array(theta)), g)
    s = max(w, theta[0]) if forward else max(w, math.pi - b_hi)
    s_u = (s if forward else max(w, (1.0 - u_hi) * wide)) / wide
    warps, cells = [], []
    for lo, hi, n, at, scale, limit, to_theta in (
            (b_lo, b_hi, kb, 0.0, s, 1.0, 1.0), (u_lo, u_hi, ku, 0.5, s_u, PEAK_CELL, wide)):
        x = (np.arange(n) + at) / (n - 1 + 2 * at)          # the grid, evenly in x
        warp = None
        if (hi - lo) / (n - 1 + 2 * at) > limit * scale:
            warp = Warp(lo, hi, PEAK_EPS * scale, not forward)
        v = lo + x * (hi - lo) if warp is None else warp.samples(n, at)
        warps.append(warp)
        cells.append((to_theta * float(np.diff(v)[0 if forward else -1]),
                      to_theta * limit * scale))
    cell, limit = max(cells, key=lambda c: c[0] / c[1])
    return PeakGrid(warps[0], warps[1], bool(max(rho) > PEAK_CONTRAST * min(rho)), w, s,
                    cell, limit)


def kernel_samples(sigma_t_D, g: float, beta_range, u_range, grid, fine: int,
                   warps=(None, None), start: Start | None = None, last=None):
    """The kernel (Float64, one launch: float32 loses sin(beta + gamma) near pi) on the SVD
    grid, ``beta_i`` from end to end and ``u_j`` at the ``grid[1]`` cell centres, and along the
    fine table axes: ``rows`` at ``fine`` betas x ``u_j``, ``cols`` at ``beta_i`` x ``fine`` u
    from end to end; evenly in the table coordinate of ``warps`` (beta, u; None: uniform).
    With ``start``, ``u_range`` is (0, 1) in each row's ``v`` and the kernel is normalised at
    ``s(beta)`` (``Start``). ``last``: table coordinates (numpy) at which the ``beta_i`` are
    sampled too (``last_cell``), a fourth array. numpy ``(grid, rows, cols[, last])``, each
    ``(C, n_beta, n_u)``."""
    (b_lo, b_hi), (u_lo, u_hi), (kb, ku) = beta_range, u_range, grid
    shapes = [(kb, ku, 0.5, None), (fine, ku, 0.5, None), (kb, fine, 0.0, None)]
    if last is not None:
        shapes.append((kb, len(last), 0.0, last))
    out, T, rows = [], mi.Float64, {}
    for nb, nu, at, nodes in shapes:
        if nb not in rows:                   # per beta row, read by its nu samples
            if warps[0] is None:
                row = opaque(b_lo, T) + T(dr.arange(mi.UInt32, nb)) * opaque((b_hi - b_lo) / (nb - 1), T)
            else:
                row = T(warps[0].samples(nb))
            row = dr.minimum(row, math.pi - BETA_EPS)
            rows[nb] = (row, sin_beta(row)) + (() if start is None else (*start.row(row),
                                                                         *start.shift(row)))
            dr.eval(rows[nb])
        row = rows[nb]
        i = dr.arange(mi.UInt32, nb * nu)
        beta, sin_b, *ends = (dr.gather(T, v, i // nu) for v in row)
        if nodes is None and warps[1] is None:
            u = opaque(u_lo, T) + (T(i % nu) + at) * opaque((u_hi - u_lo) / (nu - 1 + 2 * at), T)
        else:
            u = dr.gather(T, T(warps[1].samples(nu, at) if nodes is None else nodes), i % nu)
        if ends:                             # v in the row's [u_s, u_max]
            u = dr.fma(u, ends[1], ends[0])
        out.append(kernel_terms(beta, u * (dr.pi - beta), sigma_t_D, g, sin_b,
                                ends[2:] if ends else None))
    dr.eval(out)
    return tuple(np.array([np.asarray(v, np.float64).reshape(nb, nu) for v in k])
                 for k, (nb, nu, _, _) in zip(out, shapes))


LAST_CELL_PANELS = 40   # geometric panels of G's last cell, toward the point at infinity


def last_cell(lo: float):
    """(nodes, weights) of a quadrature of ``Int_lo^1 f(u) du`` for a kernel with a boundary
    layer at u = 1 (the point at infinity, where ``k -> 0`` for sigma_t > 0 as ``exp(-a / (1 -
    u))``, ``a ~ 2 sigma_t D sin(beta) / (pi - beta)``, however small): in ``x = 1 - u``,
    4-point Gauss-Legendre on the panels ``[h 2^-(k+1), h 2^-k]``, k < LAST_CELL_PANELS, and
    ``[0, h 2^-LAST_CELL_PANELS]``, ``h = 1 - lo``. The trapezoid rule took the cell as linear
    between ``k(lo)`` and the limit 0 and lost half of it where the layer is thinner than the
    cell (sky rays at sigma_t -> 0: 1e-3 of their in-scatter with 1024 samples)."""
    h = 1.0 - lo
    edges = np.concatenate([[0.0], h * 2.0 ** -np.arange(LAST_CELL_PANELS, -1, -1)])
    x, w = np.polynomial.legendre.leggauss(4)
    a, b = edges[:-1, None], edges[1:, None]
    return (1.0 - (0.5 * (b - a) * x + 0.5 * (b + a))).ravel(), (0.5 * (b - a) * w).ravel()


@dataclass
class LowRankTables:
    """Tables for ``C`` channels and rank ``r`` (numpy float64)."""
    A: np.ndarray              # (C, r, n_beta): A_m(beta) on beta0 + i * dbeta (peak.beta: evenly in its x)
    G: np.ndarray              # (C, r, n_u): G_m(u), u = u_min + (u_max - u_min) j / (n_u - 1)
                               # (peak.u: evenly in its x)
    singular_values: np.ndarray  # (C, K) all singular values of the grid, descending
    ranks: tuple               # kept rank per channel (A, G are zero beyond it)
    beta0: float
    dbeta: float
    u_min: float = 0.0         # the tables cover u in [u_min, u_max]
    u_max: float = 1.0
    exact: str | None = None   # why the tables are exact without an SVD (closed form), if so
    peak: PeakGrid = PeakGrid()   # the axes' warps (then A, G sample them evenly in x)
    row_error: tuple = ()      # per channel: max_i |M_i - (U_r S_r V_r^T)_i| / |M_i| of the grid
    start: Start | None = None   # rows from the rays' start (then G samples each row's v)
    packets: dict = field(default_factory=dict, repr=False, compare=False)   # A and G uploaded
                               # for the radiance stage (``radiance._packed``), when first read

    def beta_index(self, beta):
        """Sample coordinate of ``beta`` in A (Dr.Jit Float, opaque scalars)."""
        if self.peak.beta is None:
            return (beta - opaque(self.beta0)) / opaque(self.dbeta)
        return self.peak.beta.index(beta, self.A.shape[2])

    def u_index(self, u, beta=None, row=None):
        """Sample coordinate of ``u`` in G (Dr.Jit Float, opaque scalars); with ``start``, of
        ``v = (u - u_s(beta)) / span(beta)`` in row ``beta``'s G (``row``: ``Start.row(beta)``
        when computed already)."""
        if self.start is not None:
            u_s, span = self.start.row(beta) if row is None else row
            u = (u - u_s) / span
        if self.peak.u is None:
            return (u - opaque(self.u_min)) * opaque((self.G.shape[2] - 1) / (self.u_max - self.u_min))
        return self.peak.u.index(u, self.G.shape[2])

    def span(self, beta):
        """``du / dv`` of row ``beta`` (``Start.row``; 1 without ``start``): the factor of
        ``A . dG`` in the integral over u."""
        return 1.0 if self.start is None else self.start.row(beta)[1]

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
                 fine=1024, tolerance: float = 0.0, u_range=(0.0, 1.0),
                 start: Start | None = None) -> LowRankTables:
    """SVD tables over ``beta_range`` x ``u_range`` for each distinct channel of ``sigma_t``
    (see module; ``tolerance = 0`` keeps ``rank`` in every channel); with ``start`` (its
    ``u_max`` that of ``u_range``), each row over its own ``[u_s(beta), u_max]``, normalised
    at ``s(beta)`` (``Start``)."""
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
    peak = peak_grid(g, beta_range, (u_min, u_max), grid)
    if start is not None:   # the axis is v in [0, 1]: a warp keeps its end and relative density
        u_min, u_max = 0.0, 1.0
        if peak.u is not None:
            w = peak.u
            peak = replace(peak, u=Warp(0.0, 1.0, min(1.0, w.eps / (w.hi - w.lo)), w.at_hi))
    u_f = np.linspace(u_min, u_max, fine) if peak.u is None else peak.u.samples(fine)
    if g == 0 and np.all(channels * D == 0) and start is None:
        A = np.full((1, 1, fine), 1.0 / (4.0 * math.pi))
        s = np.full((1, 1), math.sqrt(kb * ku) / (4.0 * math.pi))   # the constant grid's one
        return LowRankTables(A, u_f[None, None, :].copy(), s, (1,), b_lo, dbeta, u_min, u_max,
                             "sigma_t D = 0 and isotropic phase: k = 1 / (4 pi)")
    nodes = None     # the point at infinity in range: G's last cell by ``last_cell``
    if (u_max if start is None else start.u_max) == 1.0:
        nodes, weights = last_cell(float(u_f[-2]))
    samples = kernel_samples(channels * D, g, beta_range, (u_min, u_max), grid, fine,
                             (peak.beta, peak.u), start, nodes)
    du = None
    if peak.normalise:      # column weights: the grid's u cells (M_ij ~ Int_cell_j k du)
        du = np.diff(np.linspace(u_min, u_max, ku + 1) if peak.u is None
                     else peak.u.samples(ku + 1))
    A, G, S, ranks, errors = [], [], [], [], []
    for c in range(len(channels)):
        M, rows, cols, *tail = (v[c] for v in samples)
        if du is not None:      # M = R K C: rows of unit norm; A from K C, G from R K
            rows = rows * du
            M = M * du
            rw = 1.0 / np.maximum(np.linalg.norm(M, axis=1), 1e-300)
            M = M * rw[:, None]
        if not np.max(np.abs(M)) > KERNEL_FLOOR:     # the kernel underflows: k = 0
            A.append(np.zeros((rank, fine))), G.append(np.zeros((rank, fine)))
            S.append(np.zeros(min(kb, ku))), ranks.append(1), errors.append(0.0)
            continue
        Um, s, Vt = np.linalg.svd(M, full_matrices=False)
        r = kept_rank(M, Um, s, Vt, rank, tolerance)
        fit = (Um[:, :r] * s[:r]) @ Vt[:r]
        errors.append(float(np.max(np.linalg.norm(M - fit, axis=1)
                                   / np.maximum(np.linalg.norm(M, axis=1), 1e-300))))
        s_kept = np.where(s[:r] > s[0] * 1e-12, s[:r], np.inf)   # drop null directions
        a = np.zeros((rank, fine))
        a[:r] = (rows @ Vt[:r].T).T
        proj = (Um[:, :r] if du is None else Um[:, :r] * rw[:, None]) / s_kept
        b = cols.T @ proj
        inc = 0.5 * (b[1:] + b[:-1]) * np.diff(u_f)[:, None]
        if tail:            # Int over the last cell of each beta_i's kernel, projected
            inc[-1] = (tail[0] @ weights) @ proj
        gm = np.zeros((rank, fine))
        gm[:r] = np.vstack([np.zeros((1, r)), np.cumsum(inc, axis=0)]).T
        A.append(a), G.append(gm), S.append(s), ranks.append(r)
    top = max(ranks)
    return LowRankTables(np.array(A)[:, :top], np.array(G)[:, :top], np.array(S), tuple(ranks),
                         b_lo, dbeta, u_min, u_max, peak=peak, row_error=tuple(errors),
                         start=start)
