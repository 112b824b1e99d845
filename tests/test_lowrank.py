"""epi_scatter.lowrank: the kernel against the geometry of docs/design.md §1, the SVD tables' interval
integrals against a fine numpy quadrature of the same kernel, channels and validation."""
import math
from pathlib import Path

import epi_scatter  # noqa: F401  (selects LLVM before drjit/mitsuba)
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import epi_scatter.lowrank as lowrank
from epi_scatter import Settings, load_scene, render
from epi_scatter.lowrank import PeakGrid, Warp, build_tables, kept_rank, kernel, peak_grid, phase_hg

XG, WG = np.polynomial.legendre.leggauss(24)


def quad_u(beta, ua, ub, sigma_t_D, g, panels=32, edges=None):
    """Brute force: Int_ua^ub k(beta, u) du, composite Gauss-Legendre (numpy, float64) on
    ``panels`` even panels (or between ``edges``)."""
    total = np.zeros_like(beta)
    edges = np.linspace(0, 1, panels + 1) if edges is None else edges
    for a0, b0 in zip(edges[:-1], edges[1:]):
        a, b = np.clip(a0, ua, ub), np.clip(b0, ua, ub)
        u = 0.5 * (b - a)[:, None] * XG + 0.5 * (a + b)[:, None]
        total += 0.5 * (b - a) * np.sum(WG * kernel(beta[:, None], u, sigma_t_D, g), axis=1)
    return total


def table_integral(T, c, beta, ua, ub):
    """Int_ua^ub k du from the tables, with the same linear interpolation as the radiance
    stage: sum_m A_m(beta) (G_m(ub) - G_m(ua))."""
    bgrid = T.beta0 + np.arange(T.A.shape[2]) * T.dbeta
    ugrid = np.linspace(T.u_min, T.u_max, T.G.shape[2])
    return sum(np.interp(beta, bgrid, T.A[c, m])
               * (np.interp(ub, ugrid, T.G[c, m]) - np.interp(ua, ugrid, T.G[c, m]))
               for m in range(T.rank))


def median_rel(got, ref):
    """Median relative error over the intervals whose reference did not underflow."""
    ok = ref > 0
    return float(np.median(np.abs(got[ok] - ref[ok]) / ref[ok]))


def random_intervals(rng, beta_range, n=1500):
    beta = rng.uniform(*beta_range, n)
    ua, ub = np.sort(rng.uniform(0, 1, (2, n)), axis=0)
    return beta, ua, ub


# (sigma_t, D, g, beta_range): open_fog-like, dense, forward HG, back HG behind the camera
CASES = {"open_fog": (0.15, 6.17, 0.0, (0.0, 0.82)),
         "dense": (1.2, 5.02, 0.0, (0.0, 1.0)),
         "hg_forward": (0.1, 10.05, 0.6, (0.0, 0.7)),
         "hg_back": (0.5, 4.95, -0.4, (1.2, math.pi))}
# Measured at rank 4 (grid 64 x 64, 1024 table samples, 3000 random intervals):
#   per-interval relative error median / error relative to the whole ray's integral, p99
#   open_fog 1.5e-3 / 2.5e-3, dense 1.6e-2 / 1.6e-2, hg_forward 4.7e-4 / 3.6e-4,
#   hg_back 5.1e-4 / 4.8e-4.  (The per-interval relative error's p99 is large, 0.15 for
#   open_fog, 5e9 for dense: short intervals near u = 1 where the kernel underflows; relative
#   to the whole ray, what a pixel sees, it is small.)
BOUNDS = {"open_fog": (3e-3, 4e-3), "dense": (3e-2, 2.5e-2), "hg_forward": (1e-3, 6e-4),
          "hg_back": (1e-3, 8e-4)}


@pytest.mark.parametrize("case", sorted(CASES))
def test_interval_integrals_vs_quadrature(rng, case):
    sigma_t, D, g, br = CASES[case]
    T = build_tables([sigma_t] * 3, D, g, br)
    beta, ua, ub = random_intervals(rng, br)
    got = table_integral(T, 0, beta, ua, ub)
    ref = quad_u(beta, ua, ub, sigma_t * D, g)
    whole = quad_u(beta, np.zeros_like(beta), np.ones_like(beta), sigma_t * D, g)
    err = np.abs(got - ref)
    rel_whole = err / whole
    rel = np.divide(err, ref, out=rel_whole.copy(), where=ref > 0)   # ref underflows to 0 near u = 1
    med, p99 = BOUNDS[case]
    assert np.median(rel) <= med, np.median(rel)
    assert np.percentile(rel_whole, 99) <= p99, np.percentile(rel_whole, 99)


def test_higher_rank_is_more_accurate(rng):
    sigma_t, D, g, br = CASES["open_fog"]
    beta, ua, ub = random_intervals(rng, br, 1000)
    ref = quad_u(beta, ua, ub, sigma_t * D, g)
    err = [median_rel(table_integral(build_tables([sigma_t] * 3, D, g, br, rank=r), 0,
                                     beta, ua, ub), ref) for r in (1, 2, 4, 8)]
    assert err[0] > err[1] > err[2] > err[3]                 # measured 7e-2 1e-2 1.5e-3 2e-6


@pytest.mark.parametrize("case", ["open_fog", "dense", "hg_back"])
def test_full_rank_reproduces_the_kernel(rng, case):
    """Rank 64 on a 64 x 64 grid reproduces the kernel on the grid's beta rows:
    sum_m A_m(beta_i) dG_m / du over every table cell equals the cell's trapezoid of
    k(beta_i, u). Measured, cells with u <= 0.95: rank 64 2.7e-10 (open_fog) 7e-10 (dense)
    8e-13 (hg_back) of max k; rank 4 2.8e-2, 7.6e-2, 3.8e-4. (Beyond u = 0.95 the rows
    beta_i < 0.05 fall from k(0, u) to 0 within ~beta / pi in u, which 64 u samples do not
    resolve: 3.7e-2 in the last cells for open_fog, even at full rank.) The interval
    integrals then match the quadrature (median relative error 4e-7 to 1e-5)."""
    sigma_t, D, g, br = CASES[case]
    beta_i = np.linspace(*br, 64)
    errs = {}
    for rank in (64, 4):
        T = build_tables([sigma_t] * 3, D, g, br, rank=rank, fine=63 * 16 + 1)
        uf = np.linspace(0, 1, T.G.shape[2])
        K = kernel(beta_i[:, None], uf[None, :], sigma_t * D, g)
        rec = T.A[0][:, ::16].T @ (np.diff(T.G[0], axis=1) / np.diff(uf))   # beta_i = 16 i
        E = np.abs(rec - 0.5 * (K[:, 1:] + K[:, :-1])) / K.max()
        errs[rank] = E[:, uf[1:] <= 0.95].max()
        if rank == 64:
            beta, ua, ub = random_intervals(rng, br, 1000)
            ref = quad_u(beta, ua, ub, sigma_t * D, g)
            assert median_rel(table_integral(T, 0, beta, ua, ub), ref) < 3e-5
    assert errs[64] < 1e-8, errs
    assert errs[4] > 1e3 * errs[64], errs


def test_kernel_vs_geometry(rng):
    """k = rho(theta) exp(-sigma_t (t + d_l)), t and d_l and theta measured on actual points:
    C = 0, L = D a, X = t w; theta the angle between w and X -> L."""
    D, sigma_t = 3.0, 0.4
    beta = rng.uniform(0.01, math.pi - 0.01, 5000)
    u = rng.uniform(0, 0.97, 5000)
    gamma = u * (math.pi - beta)
    a = np.array([0.0, 0.0, 1.0])
    w = np.stack([np.sin(beta), np.zeros_like(beta), np.cos(beta)], 1)
    t = D * np.sin(gamma) / np.sin(beta + gamma)
    X = t[:, None] * w
    to_l = D * a - X
    d_l = np.linalg.norm(to_l, axis=1)
    # gamma really is the angle at L between L -> C and L -> X
    g_chk = np.arctan2(np.linalg.norm(np.cross(-a, -to_l), axis=1), (-to_l) @ -a)
    np.testing.assert_allclose(g_chk, gamma, atol=1e-9)
    cos_theta = np.sum(w * to_l, axis=1) / d_l
    for g in (0.0, 0.6, -0.4):
        rho = (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * cos_theta) ** 1.5)
        ref = rho * np.exp(-sigma_t * (t + d_l))
        np.testing.assert_allclose(kernel(beta, u, sigma_t * D, g), ref, rtol=1e-9, atol=1e-300)


def test_kernel_limits():
    beta = np.linspace(0, math.pi, 9)
    # no extinction: the phase function alone, also at infinity (u = 1)
    np.testing.assert_allclose(kernel(beta, np.ones(9), 0.0, 0.0), 1 / (4 * math.pi))
    # with extinction nothing comes from infinity (beta = 0 excluded: there u = 1 is every
    # point beyond the light, and sin(pi) = 1.2e-16 > 0 makes the factor 1, k = rho e^-sigma_t D)
    assert np.all(kernel(beta[1:-1], np.ones(7), 0.5, 0.0) == 0)
    assert np.all(np.isfinite(kernel(beta, np.linspace(0, 1, 9), 40.0, 0.9)))


def test_phase_convention_matches_mitsuba_hg():
    """theta = 0 (light straight ahead along the view ray) is forward scattering: Mitsuba's hg
    with wi = -w (back to the camera) and wo = direction to the light."""
    g = 0.6
    phase = mi.load_dict({"type": "hg", "g": g})
    ang = np.linspace(0, math.pi, 7)
    wo = np.stack([np.sin(ang), np.zeros(7), np.cos(ang)], 1)     # w = +z
    mei = dr.zeros(mi.MediumInteraction3f, 7)
    mei.wi = mi.Vector3f(0, 0, -1)
    mei.sh_frame = mi.Frame3f(mei.wi)
    val, _ = phase.eval_pdf(mi.PhaseFunctionContext(None), mei,
                            mi.Vector3f(*[mi.Float(wo[:, k].astype(np.float32)) for k in range(3)]))
    np.testing.assert_allclose(np.array(val)[0] if np.ndim(val) > 1 else np.array(val),
                               phase_hg(np.cos(ang), g), rtol=1e-5)


def test_channels():
    chroma = build_tables([0.5, 0.25, 0.1], 4.95, -0.4, (1.2, math.pi))
    grey = build_tables([0.2, 0.2, 0.2], 4.95, -0.4, (1.2, math.pi))
    assert chroma.channels == 3 and grey.channels == 1
    assert chroma.A.shape == (3, 4, 1024) and chroma.G.shape == (3, 4, 1024)
    assert chroma.singular_values.shape == (3, 64)
    for c, s in enumerate([0.5, 0.25, 0.1]):                    # each channel its own medium
        one = build_tables([s] * 3, 4.95, -0.4, (1.2, math.pi))
        np.testing.assert_allclose(chroma.A[c], one.A[0], rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(chroma.G[c], one.G[0], rtol=1e-12, atol=1e-300)
    assert not np.allclose(chroma.A[0], chroma.A[2])
    np.testing.assert_array_equal(grey.G[:, :, 0], 0.0)
    assert grey.beta0 == 1.2 and grey.dbeta == pytest.approx((math.pi - 1.2) / 1023)


def test_singular_values_of_the_grid():
    sigma_t, D, g, br = CASES["hg_forward"]
    T = build_tables([sigma_t] * 3, D, g, br)
    M = kernel(np.linspace(*br, 64)[:, None], ((np.arange(64) + 0.5) / 64)[None, :],
               sigma_t * D, g)
    np.testing.assert_allclose(T.singular_values[0], np.linalg.svd(M, compute_uv=False),
                               rtol=1e-8, atol=1e-14 * T.singular_values[0, 0])


@pytest.mark.parametrize("rank,grid", [(0, (64, 64)), (-1, (64, 64)), (65, (64, 64)),
                                       (9, (8, 16))])
def test_bad_rank_raises(rank, grid):
    with pytest.raises(ValueError, match="rank"):
        build_tables([0.1] * 3, 5.0, 0.0, (0.0, 1.0), grid=grid, rank=rank)


# ------------------------------------------------------------------------------------------
# Skips: adaptive rank, the u range of the visible points, the unattenuated closed form
# ------------------------------------------------------------------------------------------
def _row_error(M, r):
    U, s, Vt = np.linalg.svd(M, full_matrices=False)
    approx = (U[:, :r] * s[:r]) @ Vt[:r]
    return np.max(np.linalg.norm(M - approx, axis=1) / np.linalg.norm(M, axis=1))


def test_kept_rank_is_the_smallest_within_tolerance(rng):
    M = rng.normal(size=(20, 2)) @ rng.normal(size=(2, 30)) + 1e-6 * rng.normal(size=(20, 30))
    U, s, Vt = np.linalg.svd(M, full_matrices=False)
    assert kept_rank(M, U, s, Vt, 8, 1e-3) == 2
    assert kept_rank(M, U, s, Vt, 8, 0.0) == 8                  # nothing is within 0: the cap
    assert kept_rank(M, U, s, Vt, 1, 1e-3) == 1


@pytest.mark.parametrize("case", sorted(CASES))
def test_adaptive_rank_per_channel(case):
    """Each channel keeps the smallest rank whose every beta row of the grid is within the
    tolerance; a channel is never given more than ``rank``."""
    sigma_t, D, g, br = CASES[case]
    sig = [sigma_t, 0.5 * sigma_t, 0.1 * sigma_t]
    T = build_tables(sig, D, g, br, rank=8, tolerance=1e-3)
    beta = np.linspace(*br, 64)[:, None]
    u = ((np.arange(64) + 0.5) / 64)[None, :]
    for c, s_t in enumerate(sig):
        M = kernel(beta, u, s_t * D, g)
        r = T.ranks[c]
        assert 1 <= r <= 8 and (r == 8 or _row_error(M, r) <= 1e-3)
        assert r == 1 or _row_error(M, r - 1) > 1e-3
        np.testing.assert_array_equal(T.A[c, r:], 0.0)          # dropped ranks add nothing
    assert T.rank == max(T.ranks)


def test_u_range_of_the_visible_points(rng):
    """Tables over u in [0, 0.6] are at least as accurate on intervals inside it as the full
    range tables (measured median relative error 7.3e-8 against 1.1e-3, open_fog; with other
    intervals dense 3.3e-4 against 1.0e-2): the kernel's steep end near u = 1 is left out."""
    sigma_t, D, g, br = CASES["open_fog"]
    beta, ua, ub = random_intervals(rng, br)
    ua, ub = 0.6 * ua, 0.6 * ub
    ref = quad_u(beta, ua, ub, sigma_t * D, g)
    part = median_rel(table_integral(build_tables([sigma_t] * 3, D, g, br, u_range=(0.0, 0.6)), 0,
                                     beta, ua, ub), ref)
    full = median_rel(table_integral(build_tables([sigma_t] * 3, D, g, br), 0, beta, ua, ub), ref)
    assert part <= 1e-2 * full and part <= 1e-6, (part, full)
    for bad in ((0.0, 0.0), (0.5, 0.4), (-0.1, 0.5), (0.0, 1.5)):
        with pytest.raises(ValueError, match="u_range"):
            build_tables([0.1] * 3, 5.0, 0.0, br, u_range=bad)


def test_unattenuated_isotropic_closed_form(rng):
    """sigma_t = 0, g = 0: k = 1 / (4 pi) everywhere, so Int_ua^ub k du = (ub - ua) / (4 pi)
    exactly, with rank 1 and no SVD."""
    T = build_tables([0.0] * 3, 5.0, 0.0, (0.0, 1.0), u_range=(0.1, 0.8))
    assert T.exact and T.ranks == (1,)
    beta, ua, ub = random_intervals(rng, (0.0, 1.0))
    ua, ub = 0.1 + 0.7 * ua, 0.1 + 0.7 * ub
    np.testing.assert_allclose(table_integral(T, 0, beta, ua, ub), (ub - ua) / (4 * math.pi),
                               rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(quad_u(beta, ua, ub, 0.0, 0.0), (ub - ua) / (4 * math.pi), rtol=1e-12)
    assert build_tables([0.0] * 3, 5.0, 0.3, (0.0, 1.0)).exact is None     # HG: the SVD


# ------------------------------------------------------------------------------------------
# Phase peak: warped u axis, rows normalised (peak_grid), against a dense direct quadrature
# ------------------------------------------------------------------------------------------
DENSE_EDGES = np.unique(np.concatenate([np.linspace(0, 1, 129), np.geomspace(1e-9, 1 / 128, 48),
                                        1 - np.geomspace(1e-9, 1 / 128, 48)]))


def dense_u(beta, ua, ub, sigma_t_D, g):
    """Slow and obviously correct: Int_ua^ub k(beta, u) du by 24-point Gauss-Legendre on 128
    even panels plus 48 geometric ones towards each end (down to 1e-9), where the HG peak
    sits (agrees with 4x the panels to 1.3e-13 at g = 0.99)."""
    return quad_u(beta, ua, ub, sigma_t_D, g, edges=DENSE_EDGES)


def index_of(warp, lo, hi, n, v):
    """Sample coordinate of ``v`` in an ``n``-sample table over [lo, hi], as radiance reads it
    (``LowRankTables.beta_index`` / ``u_index``): linear in ``v``, or in the warp's x."""
    return (v - lo) / (hi - lo) * (n - 1) if warp is None else warp.coordinate(v) * (n - 1)


def lookup_integral(T, beta, ua, ub):
    """``table_integral`` with the radiance stage's reads: linear in the sample coordinate."""
    nb, nu = T.A.shape[2], T.G.shape[2]
    hi = T.beta0 + (nb - 1) * T.dbeta
    xb = index_of(T.peak.beta, T.beta0, hi, nb, beta)
    xa, xe = (index_of(T.peak.u, T.u_min, T.u_max, nu, v) for v in (ua, ub))
    at_b, at_u = np.arange(nb), np.arange(nu)
    return sum(np.interp(xb, at_b, T.A[0, m]) * (np.interp(xe, at_u, T.G[0, m])
                                                 - np.interp(xa, at_u, T.G[0, m]))
               for m in range(T.rank))


# forward_fog- and backward_fog-like: (sigma_t, D, g, beta_range)
# (the wide ones: beta from the light to 1.5 (both axes warped), and from 0.5 to pi (u warped))
PEAKS = {"forward": (0.1, 10.04, 0.99, (0.0, 0.6)),
         "backward": (0.15, 4.08, -0.95, (math.pi - 0.7, math.pi)),
         "forward_wide": (0.1, 10.04, 0.99, (0.0, 1.5)),
         "backward_wide": (0.15, 4.08, -0.95, (0.5, math.pi))}
# Measured (3000 intervals, a third from the camera, error relative to the whole ray's
# integral), p99 and max; without the peak grid (uniform, unweighted) p99 and max:
#   forward 0.0134 0.026 (6.9 7.2), backward 1.2e-3 2.2e-3 (0.017 0.023),
#   forward_wide 0.0129 0.019 (9.2 9.3), backward_wide 0.0156 0.031 (0.43 0.62).
PEAK_BOUNDS = {"forward": (0.02, 0.04, 1.0), "backward": (2e-3, 4e-3, 1e-2),
               "forward_wide": (0.02, 0.03, 1.0), "backward_wide": (0.025, 0.05, 0.1)}


def test_warp_inverts_and_matches_its_lookup():
    for warp in (Warp(0.0, 1.0, 8e-4, False), Warp(0.3, 2.9, 0.01, True)):
        x = np.linspace(0, 1, 257)
        v = warp.values(x)
        np.testing.assert_allclose(warp.coordinate(v), x, atol=1e-12)
        assert np.all(np.diff(v) > 0) and v[0] == pytest.approx(warp.lo) and v[-1] == pytest.approx(warp.hi)
        near = np.diff(v)[-1 if warp.at_hi else 0]          # dense at the peak end
        assert near < 0.1 * (warp.hi - warp.lo) / 256
        assert np.diff(v).max() <= 2 * (warp.hi - warp.lo) / 256 * (1 + 1e-9)
        got = np.asarray(warp.index(mi.Float(v.astype(np.float32)), 1024))
        np.testing.assert_allclose(got, 1023 * warp.coordinate(v.astype(np.float32)), atol=2e-3)


def test_peak_grid_decisions():
    """Small |g| keeps the uniform, unweighted grid (the images stay bitwise the same); a peak
    narrower than the u cells warps u and normalises the rows; a kernel grid too small to
    resolve the peak even warped says so."""
    for g in (0.0, 0.6, -0.4):
        plain = peak_grid(g, (0.0, 0.7), (0.0, 1.0), (64, 64))
        assert (plain.beta, plain.u, plain.normalise, plain.resolved) == (None, None, False, True)
    fwd = peak_grid(0.99, (0.0, 0.6), (0.0, 1.0), (64, 64))
    assert fwd.u is not None and not fwd.u.at_hi and fwd.beta is None and fwd.normalise
    assert fwd.resolved and fwd.width == pytest.approx(0.01)
    back = peak_grid(-0.95, (math.pi - 0.7, math.pi), (0.0, 1.0), (64, 64))
    assert back.normalise and back.resolved
    wide = peak_grid(-0.95, (0.5, math.pi), (0.0, 1.0), (32, 64))    # beta cell 0.085 > 0.05
    assert wide.u is not None and wide.u.at_hi and wide.beta is not None and wide.beta.at_hi
    assert not peak_grid(0.99, (0.0, 0.6), (0.0, 1.0), (8, 8)).resolved


@pytest.mark.parametrize("case", sorted(PEAKS))
def test_peaked_tables_vs_dense_quadrature(rng, case, monkeypatch):
    sigma_t, D, g, br = PEAKS[case]
    n = 3000
    beta = np.minimum(rng.uniform(*br, n), math.pi - 1e-6)
    ua, ub = np.sort(rng.uniform(0, 1, (2, n)), axis=0)
    ua[:n // 3] = 0.0                                       # from the camera: the peak
    ref = dense_u(beta, ua, ub, sigma_t * D, g)
    whole = dense_u(beta, np.zeros(n), np.ones(n), sigma_t * D, g)
    p99, worst, plain_p99 = PEAK_BOUNDS[case]
    err = np.abs(lookup_integral(build_tables([sigma_t] * 3, D, g, br), beta, ua, ub) - ref) / whole
    assert np.percentile(err, 99) <= p99 and err.max() <= worst, (np.percentile(err, 99), err.max())
    monkeypatch.setattr(lowrank, "peak_grid", lambda *a: PeakGrid())       # the plain grid
    plain = np.abs(lookup_integral(build_tables([sigma_t] * 3, D, g, br), beta, ua, ub) - ref) / whole
    assert np.percentile(plain, 99) >= plain_p99, np.percentile(plain, 99)


def test_unresolved_peak_warns():
    """forward_fog (g = 0.99) at 32^2: no warning at the defaults; an 8 x 8 grid cannot
    resolve the 0.01 rad peak, and rank 3 leaves a row error of 0.18 (at 256^2 its FLIP is
    0.029, above 0.02): the render says so, with the figures."""
    setup = load_scene(str(Path(__file__).parents[1] / "mitsuba_scenes" / "forward_fog.xml"), res=32)
    ok = render(setup)
    assert "phase peak" not in ok.warnings and max(ok.parts["lowrank"].row_error) < 0.1
    text = render(setup, Settings(kernel_grid=(8, 8))).warnings["phase peak"]
    assert "1 - |g| = 0.01" in text and "kernel_grid 8x8" in text
    text = render(setup, Settings(rank=3)).warnings["phase peak"]
    assert "rank-3 tables leave a relative error of 0.18" in text


def visible_integral(beta, t0, t1, sigma_t, D, g, s):
    """``Int_t0^t1 rho(theta) exp(-sigma_t (t - s + d_l)) D sin(beta) / d_l^2 dt`` (= the
    normalised kernel's ``Int dgamma``, numpy float64): Gauss-Legendre on panels graded
    geometrically from t0 (the attenuation length 1 / sigma_t), in the obvious geometry."""
    edges = np.unique(np.concatenate([[t0, t1], t0 + np.geomspace(1e-3, 1e3, 61) / sigma_t]))
    edges = edges[(edges >= t0) & (edges <= t1)]
    x, w = np.polynomial.legendre.leggauss(16)
    lo, hi = edges[:-1, None], edges[1:, None]
    t = 0.5 * (hi - lo) * x + 0.5 * (hi + lo)
    p = t[..., None] * np.array([math.sin(beta), 0.0, math.cos(beta)]) - [0.0, 0.0, D]
    d_l = np.linalg.norm(p, axis=-1)
    cos_theta = -(p @ [math.sin(beta), 0.0, math.cos(beta)]) / d_l     # view dir . to light
    f = phase_hg(cos_theta, g) * np.exp(-sigma_t * (t - s + d_l)) * D * math.sin(beta) / d_l ** 2
    return float(np.sum(0.5 * (hi - lo) * w * f))


# (light distance D, sigma_t): inside the near-clip sphere (0.01) and just outside it
NEAR = {"inside": (0.004, 2000.0), "outside": (0.02, 800.0)}


@pytest.mark.parametrize("where", NEAR)
def test_rows_from_the_rays_start_vs_quadrature(where):
    """``Start``: tables normalised at s(beta) = near / cos(beta - beta_f), each row over the
    visible [u_s(beta), 1]; a ray at beta from s (or beyond it) to its end: the tables'
    integral (the radiance stage's lookups: ``u_index(u, beta)``, ``span``) against
    ``visible_integral``, relative to the ray's own integral, within 2e-3 (measured: 2.4e-4
    inside, 3.2e-4 outside)."""
    D, sigma_t = NEAR[where]
    g, near, forward = 0.4, 0.01, 0.2
    br = (0.05, 0.6)
    start = lowrank.Start(near, forward, 0.0, D, 1.0)
    T = build_tables([sigma_t] * 3, D, g, br, rank=6, tolerance=1e-4, start=start)
    errs = []
    for beta in np.linspace(0.08, 0.58, 7):
        s = near / math.cos(beta - forward)
        for t0, t1 in ((s, s + 3 / sigma_t), (s, 50.0), (s + 1 / sigma_t, s + 4 / sigma_t)):
            ref = visible_integral(beta, t0, t1, sigma_t, D, g, s)
            b = mi.Float([beta, beta])
            gam = np.array([math.atan2(t * math.sin(beta), D - t * math.cos(beta))
                            for t in (t0, t1)])
            x = np.asarray(T.u_index(mi.Float(gam / (math.pi - beta)), b), np.float64)
            xb = float(np.asarray(T.beta_index(mi.Float(beta)))[0])
            at = np.arange(T.G.shape[2])
            got = (math.pi - beta) * float(np.asarray(T.span(mi.Float(beta)))[0]) * sum(
                np.interp(xb, np.arange(T.A.shape[2]), T.A[0, m])
                * (np.interp(x[1], at, T.G[0, m]) - np.interp(x[0], at, T.G[0, m]))
                for m in range(T.rank))
            errs.append(abs(got - ref) / ref)
    assert max(errs) < 2e-3, max(errs)


# sigma_t D: bound on the tables' error of a sky ray's integral (from u = 0 and 0.5 to 1)
SKY = {6e-7: 3e-5, 1e-3: 1e-4, 0.1: 2e-4}


@pytest.mark.parametrize("sigma_t_D", SKY)
def test_sky_rays_keep_the_last_cell(sigma_t_D):
    """Rays to infinity (u -> 1) in clear fog: the kernel stays near rho until ``1 - u ~
    sigma_t D`` and is 0 at u = 1 (its limit for sigma_t > 0), a boundary layer thinner than
    G's last cell. Tables (``lowrank.last_cell``) against Gauss-Legendre on panels graded
    geometrically towards u = 1, g = 0.3, relative error within ``SKY``. Measured, max over
    the two starts: 2.1e-5, 6.5e-5, 1.3e-4; with the last cell by the trapezoid rule, which
    lost half of it: 9.4e-4, 3.1e-4, 1.3e-4 (at sigma_t D = 0.1 the layer spans several
    cells: the tables' own error)."""
    D, g = 5.0, 0.3
    T = build_tables([sigma_t_D / D] * 3, D, g, (0.2, 2.5))
    assert T.u_max == 1.0
    beta = np.linspace(0.25, 2.45, 9)
    edges = np.unique(np.concatenate([np.linspace(0.0, 0.5, 9),
                                      1.0 - 0.5 * 2.0 ** -np.arange(0, 60), [1.0]]))
    err = 0.0
    for ua in (0.0, 0.5):
        lo, hi = np.full_like(beta, ua), np.ones_like(beta)
        ref = quad_u(beta, lo, hi, sigma_t_D, g, edges=edges)
        err = max(err, float(np.max(np.abs(table_integral(T, 0, beta, lo, hi) - ref) / ref)))
    assert err <= SKY[sigma_t_D], err
