"""The validated envelope: conditions under which a render may be outside the accuracy the
project promises (README: in-scatter relMSE <= 2e-4 at the default settings), each a small
function of a pass's stage results that returns a warning (naming the figure) or None.
``light_pass`` calls ``check`` with one line; the warnings land in ``Result.warnings`` next to
the passes' own ("phase peak", "sun path", "corrupt stage data", "near-clip overflow").

Table error (``table_error``). The low-rank tables stand for the visibility-free kernel
integral of each ray, ``L_u = sigma_s I Int_t0^t1 rho(theta) / r^2 exp(-sigma_t (t - t0 +
r)) dt`` (the near-clip factor ``exp(sigma_t (t0 - offset))`` included, as the image has it; ``offset`` where the rows start at ``lowrank.Start``). On every
k-th camera ray (``SAMPLE_RAYS`` at most) the render's closed form, ``sigma_s I h(beta)
sum_m A_m(beta) (G_m(u_b) - G_m(u_a))`` read from the float32 tables as the radiance stage
reads them (``radiance.combine``), is compared with ``L_u`` by a float64 Gauss-Legendre
quadrature in t (``unshadowed``: panels graded geometrically around the point nearest the
light); the figure is their floored relMSE ``mean((ours - L_u)^2 / (L_u^2 + eps S^2))``, S
the 99th percentile of ``L_u``, eps = ``RELMSE_EPS`` (the validation's metric). It measures
every error of the tables alike: the rank, the grid against the phase peak, a kernel that
underflows float32 or loses its digits in ``G(u_b) - G(u_a)`` where the medium in front of
the rays' start is thick (the factor ``exp(sigma_t t0)`` amplifies the tables' error
relative to the bright part of their row). It does not see visibility (the occluders). Rays
within ``CORE`` of the light (where the halo is clamped, ``light_pass.halo_floor``) or of
its antipode are left out, as the validation leaves them out.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

TABLE_RELMSE = 2e-4     # the README's in-scatter promise: a larger figure warns
RELMSE_EPS = 1e-2       # the floor of the relMSE (validation.metrics.RELMSE_EPS)
FLOAT32_TINY = float(np.finfo(np.float32).tiny)
SAMPLE_RAYS = 128       # rays checked: every k-th, k the smallest giving at most this many
CORE = 1e-5             # rays within this angle (rad) of the light or its antipode: not checked
PANELS = 4.0 ** np.arange(-3, 26)   # panel ends tc +- b 4^k around the nearest point
NODES = np.polynomial.legendre.leggauss(8)


def floored_relmse(ours: np.ndarray, ref: np.ndarray) -> float:
    """``mean((ours - ref)^2 / (ref^2 + eps S^2))``, S the P99 of |ref| (else its maximum); 0
    where S is below float32's normal range (the image is 0 there, whatever the tables); a
    non-finite ``ours`` counts as infinite, a non-finite ``ref`` (a ray through the light)
    not at all."""
    known = np.isfinite(ref)
    ours, ref = ours[known], ref[known]
    S = float(np.percentile(np.abs(ref), 99) or np.abs(ref).max()) if ref.size else 0.0
    if S < FLOAT32_TINY:
        return 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        q = ((ours - ref) / S) ** 2 / ((ref / S) ** 2 + RELMSE_EPS)
    return float(np.mean(np.where(np.isfinite(q), q, np.inf)))


def unshadowed(C, L, w, t0, t1, sigma_s_I, sigma_t, g: float) -> np.ndarray:
    """``L_u`` of the module docstring (3 x n, float64) for rays from ``C`` along ``w`` (n x 3)
    over ``[t0, t1]`` (t1 may be inf), a point light at ``L``: 8-point Gauss-Legendre on
    panels ``[0, t1 - t0]`` cut at the point nearest the light, ``tc``, and at
    ``tc +- b 4^k`` (b its distance to the light; ``PANELS``)."""
    from .lowrank import phase_hg
    o = C + t0[:, None] * w
    t_max = np.minimum(t1 - t0, 1e30)
    tc = np.clip(np.einsum("ij,ij->i", L - o, w), 0.0, t_max)
    b = np.maximum(np.linalg.norm(L - (o + tc[:, None] * w), axis=1), 1e-12)
    # panels wider than every ray's segment fall on its ends (zero width): left out
    panels = PANELS[PANELS < 4.0 * np.max(t_max / b)]
    ends = np.concatenate([np.zeros((len(w), 1)), t_max[:, None], tc[:, None],
                           tc[:, None] - b[:, None] * panels,
                           tc[:, None] + b[:, None] * panels], axis=1)
    ends = np.sort(np.clip(ends, 0.0, t_max[:, None]), axis=1)
    lo, hi = ends[:, :-1, None], ends[:, 1:, None]
    x, wts = NODES
    t = 0.5 * (hi - lo) * x + 0.5 * (hi + lo)                       # (rays, panels, nodes)
    v = L - (o[:, None, None, :] + t[..., None] * w[:, None, None, :])
    r = np.maximum(np.linalg.norm(v, axis=-1), 1e-300)
    # a node on the light (a ray through it) is inf, as the in-scatter there
    with np.errstate(under="ignore", over="ignore", divide="ignore", invalid="ignore"):
        f = phase_hg(np.einsum("rpkc,rc->rpk", v, w) / r, g) / r ** 2 * 0.5 * (hi - lo) * wts
        path = t + r
        sums = {st: np.sum(f * np.exp(-st * path), axis=(1, 2)) for st in set(sigma_t)}
    return np.array([s * sums[st] for s, st in zip(sigma_s_I, sigma_t)])


def table_relmse(frame, tables, sigma_s_I, w, beta, gamma_min, gamma_max, beta_min, sigma_t,
                 g: float, t0, t1, offset=0.0) -> float:
    """The table-error figure of the module docstring over every k-th camera ray: directions
    ``w``, ``beta``, ``[gamma_min, gamma_max]``, camera distances ``[t0, t1]`` in the medium
    (Dr.Jit), for a pass with ``tables`` and ``sigma_s_I``, ``sigma_t`` (RGB), HG ``g``, whose
    tables count the view attenuation from ``offset`` (``LightPass.offset``: 0, or per ray
    where their rows start at ``lowrank.Start``), so the image's factor is
    ``exp(sigma_t (t0 - offset))``."""
    from .radiance import _accumulator, _zeros, combine
    n = dr.width(beta)
    if n == 0 or tables.exact:
        return 0.0
    idx = dr.arange(mi.UInt32, 0, n, -(-n // SAMPLE_RAYS))
    b, g0, g1, s0, s1 = (dr.gather(mi.Float, v, idx) for v in
                         (beta, gamma_min, gamma_max, t0, t1))
    off = dr.gather(mi.Float, offset, idx) if isinstance(offset, mi.Float) else mi.Float(offset)
    seen = (g1 > g0) & (b > CORE) & (b < dr.pi - CORE)
    C, r, N = tables.channels, tables.rank, dr.width(idx)
    acc = _accumulator(tables, b)
    ours = combine(frame, tables, np.broadcast_to(sigma_s_I, 3), b,
                   acc(acc(_zeros(C * r, N), g1, 1.0, seen), g0, -1.0, seen), beta_min)
    keep = np.asarray(seen, bool)
    if not keep.any():
        return 0.0
    sig = np.broadcast_to(np.asarray(sigma_t, np.float64), 3)
    start, end = (np.asarray(v, np.float64)[keep] for v in (s0, s1))
    counted = start - np.broadcast_to(np.asarray(off, np.float64), keep.shape)[keep]
    with np.errstate(over="ignore", invalid="ignore"):
        ours = np.asarray(ours, np.float64).reshape(3, -1)[:, keep] * np.exp(sig[:, None] * counted)
    dirs = np.asarray(dr.gather(mi.Vector3f, w, idx), np.float64).reshape(3, -1).T[keep]
    ref = unshadowed(frame.C, frame.L, dirs, start, end,
                     np.broadcast_to(np.asarray(sigma_s_I, np.float64), 3), sig, g)
    return floored_relmse(ours, ref)


def table_error(frame, tables, *args) -> str | None:
    """The "table error" warning when ``table_relmse(frame, tables, *args)`` exceeds
    ``TABLE_RELMSE``."""
    fig = table_relmse(frame, tables, *args)
    if fig <= TABLE_RELMSE:
        return None
    return (f"the rank-{tables.rank} tables' unshadowed in-scatter has a relMSE of {fig:.2g} "
            f"against a quadrature of the kernel on sampled rays, above {TABLE_RELMSE:g}: the "
            "image may be wrong (a thick medium in front of where the rays start amplifies "
            "the tables' error; a higher rank or kernel_grid lowers it)")


def check(frame, tables, sigma_s_I, w, beta, gamma_min, gamma_max, beta_min, sigma_t, g,
          t0, t1, offset=0.0) -> dict:
    """The warnings of a light pass's conditions (name: message), for ``LightPass.warnings``."""
    found = {"table error": table_error(frame, tables, sigma_s_I, w, beta, gamma_min,
                                        gamma_max, beta_min, sigma_t, g, t0, t1, offset)}
    return {k: v for k, v in found.items() if v is not None}
