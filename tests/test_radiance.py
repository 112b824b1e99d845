"""epi_scatter.radiance: ``integrate`` against the closed form at sigma_t = 0 (docs/design.md §2) and
against a brute-force numpy integration of the kernel over the lit leaves of the rectified
map (the same visibility model: nearest slice, or the linear blend of the two nearest)."""
import math

import epi_scatter  # noqa: F401  (selects LLVM before drjit/mitsuba)
import mitsuba as mi
import numpy as np
import pytest

from conftest import camera_dict, point_light, scene_dict, setup_of, slice_coordinate, to_np
from epi_scatter.depth import trace_camera
from epi_scatter.epipolar import gamma_at, make_frame, screen_slices, view_angles
from epi_scatter.lowrank import build_tables
from epi_scatter.minmax import build_tree
from epi_scatter.radiance import integrate
from epi_scatter.rectify import rectify

SIGMA_S_I = np.array([0.7, 1.0, 2.0])


class Staged:
    """The stages up to the tables, run by hand (no pipeline)."""

    def __init__(self, setup, sigma_t, g=0.0, n_gamma=256, n_slices=None, rank=4):
        self.setup = setup
        cam = setup.camera
        self.rays = trace_camera(setup)
        f = self.frame = make_frame(cam.origin, setup.light.position)
        self.slices = screen_slices(f, cam, setup.scene.sensors()[0], n_slices)
        self.beta, self.alpha = view_angles(f, self.rays.direction)
        self.gmin = gamma_at(self.beta, self.rays.start, f.D)
        self.gmax = gamma_at(self.beta, self.rays.depth, f.D)
        self.rect = rectify(f, self.slices, n_gamma, math.pi - self.slices.beta_range[0],
                            setup.light, setup.scene)
        self.tree = build_tree(self.rect)
        self.tables = build_tables(np.broadcast_to(sigma_t, 3), f.D, g, self.slices.beta_range,
                                   rank=rank)
        self.sigma_t, self.g = np.broadcast_to(np.asarray(sigma_t, float), (3,)), g

    def integrate(self, interpolate=True, sigma_s_I=SIGMA_S_I):
        return integrate(self.frame, self.slices, self.rect, self.tree, self.tables, sigma_s_I,
                         self.beta, self.alpha, self.gmin, self.gmax, interpolate)


def closed_form(st, sigma_s_I=SIGMA_S_I):
    """sigma_s I (gamma_max - gamma_min) / (4 pi D sin beta): isotropic, sigma_t = 0, no occluder."""
    b, g0, g1 = to_np(st.beta), to_np(st.gmin), to_np(st.gmax)
    return sigma_s_I[None, :] * ((g1 - g0) / (4 * math.pi * st.frame.D * np.sin(b)))[:, None]


def _empty(near_clip=None, width=24, height=20):
    return setup_of(scene_dict(camera_dict((0.3, 0.2, 5.0), (0.0, 0.0, 0.0), fov=60, width=width,
                                           height=height, near_clip=near_clip),
                               point_light((0.6, 0.9, 0.5), 20.0)))


@pytest.mark.parametrize("interpolate", [True, False])
@pytest.mark.parametrize("rank", [1, 4])
def test_closed_form_no_extinction(small_setup, interpolate, rank):
    st = Staged(small_setup("open_fog", 24), 0.0, rank=rank)
    ins = st.integrate(interpolate)
    got, ref = to_np(ins.radiance), closed_form(st)
    np.testing.assert_allclose(got, ref, rtol=1e-4)         # measured 3e-7
    assert np.all(to_np(ins.intervals) == 1) and not to_np(ins.unfinished).any()


# 194 slices (open_fog's automatic count at 32 x 32) hits the float32 trap of Slices.index
# (test_epipolar.py::test_slices_index_wraps_float32_trap): the second pick of the seam pixels is
# slice 194, one past the trees, and what the gather reads there is undefined (seen: 35 % too
# dark; another run: right by chance), so it cannot be a strict xfail here.
@pytest.mark.parametrize("n", [64, 100])
def test_closed_form_across_the_seam(small_setup, n):
    """open_fog at 32 x 32: the pixels between the last slice and slice 0 of the full circle
    get the closed form too."""
    st = Staged(small_setup("open_fog", 32), 0.0, n_gamma=64, n_slices=n)
    assert (to_np(st.slices.coordinate(st.alpha)) > n - 1).any()
    np.testing.assert_allclose(to_np(st.integrate(True).radiance), closed_form(st), rtol=1e-4)


def test_closed_form_from_a_far_near_clip():
    """gamma_min > 0: the integration starts at the camera ray's near-clip origin."""
    st = Staged(_empty(near_clip=2.0), 0.0)
    assert np.median(to_np(st.gmin)) > 0.3
    np.testing.assert_allclose(to_np(st.integrate().radiance), closed_form(st), rtol=1e-4)


def test_linear_in_sigma_s_I(small_setup):
    st = Staged(small_setup("open_fog", 16), 0.15)
    a = to_np(st.integrate(sigma_s_I=np.array([1.0, 1.0, 1.0])).radiance)
    b = to_np(st.integrate(sigma_s_I=np.array([0.0, 2.0, 5.0])).radiance)
    np.testing.assert_allclose(b, a * [0.0, 2.0, 5.0], rtol=1e-6)


# ------------------------------------------------------------------------------------------
# brute force with occluders
# ------------------------------------------------------------------------------------------
XG, WG = np.polynomial.legendre.leggauss(6)


def k_numpy(beta, gamma, sigma_t_D, g):
    """rho(beta + gamma) exp(-sigma_t D (sin beta + sin gamma) / sin(beta + gamma)) (docs/design.md §2)."""
    th = beta + gamma
    rho = (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * np.cos(th)) ** 1.5)
    s = np.sin(th)
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        tau = sigma_t_D * (np.sin(beta) + np.sin(gamma)) / s
        return np.where(s > 0, rho * np.exp(-tau), 0.0 if sigma_t_D > 0 else rho)


def numpy_picks(sl, alpha, interpolate):
    """Brute force slice choice: [(index, weight)] per lane (wrap on the full circle, else clamp)."""
    s = slice_coordinate(sl, alpha)
    fix = ((lambda i: np.mod(i, sl.count)) if sl.full_circle
           else (lambda i: np.clip(i, 0, sl.count - 1)))
    if not interpolate:
        return [(fix(np.floor(s + 0.5).astype(int)), np.ones_like(s))]
    s0 = np.floor(s)
    f = s - s0
    return [(fix(s0.astype(int)), 1 - f), (fix(s0.astype(int) + 1), f)]


def brute_inscatter(st, interpolate):
    """numpy: sigma_s I / (D sin beta) * sum_j w_j Int_{leaf j, clipped} k dgamma, and the same
    without visibility (the scale errors are measured against)."""
    beta, alpha = to_np(st.beta), to_np(st.alpha)
    g0, g1 = to_np(st.gmin), to_np(st.gmax)
    S, n, dg = st.rect.n_slices, st.rect.n_gamma, st.rect.dgamma
    B = to_np(st.rect.B).reshape(S, n).astype(np.float32)
    W = None if st.rect.weight is None else to_np(st.rect.weight).reshape(S, n)
    picks = numpy_picks(st.slices, alpha, interpolate)
    b32 = beta.astype(np.float32)
    lit = np.zeros((3, beta.size))
    free = np.zeros((3, beta.size))
    for j in range(n):
        lo, hi = np.maximum(j * dg, g0), np.minimum((j + 1) * dg, g1)
        inside = hi > lo
        if not inside.any():
            continue
        gam = 0.5 * (hi - lo)[:, None] * XG + 0.5 * (hi + lo)[:, None]
        w = np.zeros(beta.size)
        for idx, wt in picks:
            vis = B[idx, j] > b32
            w += wt * np.where(vis, 1.0 if W is None else W[idx, j], 0.0)
        for c in range(3):
            kint = 0.5 * (hi - lo) * np.sum(WG * k_numpy(beta[:, None], gam,
                                                         st.sigma_t[c] * st.frame.D, st.g), 1)
            kint = np.where(inside, kint, 0.0)
            lit[c] += w * kint
            free[c] += kint
    pre = SIGMA_S_I[:, None] / (st.frame.D * np.sin(beta))[None, :]
    return (pre * lit).T, (pre * free).T


# stem, sigma_t, g, rank, slice interpolation
CASES = {"shafts_point-linear": ("shafts_point", 0.12, 0.0, 16, True),
         "shafts_point-nearest": ("shafts_point", 0.12, 0.0, 16, False),
         "spot_window-linear": ("spot_window", 0.1, 0.0, 16, True),
         "facing_light_hg-linear": ("facing_light", 0.1, 0.6, 16, True),
         "chromatic_back-nearest": ("chromatic_back", [0.5, 0.25, 0.1], -0.4, 8, False)}


@pytest.fixture(scope="module")
def staged(small_setup):
    cache = {}

    def get(stem, sigma_t, g, rank):
        key = (stem, str(sigma_t), g, rank)
        if key not in cache:
            cache[key] = Staged(small_setup(stem, 20), sigma_t, g, n_gamma=128, rank=rank)
        return cache[key]
    return get


@pytest.mark.parametrize("case", sorted(CASES))
def test_integrate_vs_brute_force_over_lit_leaves(staged, case):
    """Measured max |error| / the pixel's unshadowed in-scatter (20 x 20, 128 gamma samples):
    shafts_point 9.2e-5 (rank 16, linear and nearest: the tables' own error at small beta),
    spot_window 1.7e-6, facing_light 1.2e-5, chromatic_back 9e-7 (rank 8)."""
    stem, sigma_t, g, rank, interpolate = CASES[case]
    st = staged(stem, sigma_t, g, rank)
    ins = st.integrate(interpolate)
    got = to_np(ins.radiance)
    ref, free = brute_inscatter(st, interpolate)
    assert np.all(np.isfinite(got)) and np.all(got >= 0)
    assert not to_np(ins.unfinished).any()
    err = np.abs(got - ref) / free.max(axis=1, keepdims=True)
    assert np.max(err) <= 1.5e-4, np.max(err)
    assert (ref < 0.9 * free).mean() > 0.05                  # the occluders matter here


def test_mixed_mass_is_the_kernel_over_the_disagreeing_leaves(staged):
    """``Inscatter.mixed_mass`` (blended slices): per ray the unshadowed in-scatter of the
    leaves where the two slices disagree (numpy: ``sigma_s I / (D sin beta)`` times
    ``k_numpy`` by Gauss-Legendre over each such leaf, clipped to the segment, the channels
    summed), on the rays with at most
    ``RECORD_RUNS`` runs of them (the walk records those); 0 on rays with none; the image is
    that of the walk without it."""
    from epi_scatter.radiance import RECORD_RUNS
    st = staged("shafts_point", 0.12, 0.0, 16)
    plain = st.integrate(True)
    ins = integrate(st.frame, st.slices, st.rect, st.tree, st.tables, SIGMA_S_I, st.beta,
                    st.alpha, st.gmin, st.gmax, True, mixed_mass=True)
    assert np.array_equal(to_np(ins.radiance), to_np(plain.radiance)) and plain.mixed_mass is None
    beta, alpha, g0, g1 = (to_np(v) for v in (st.beta, st.alpha, st.gmin, st.gmax))
    S, n, dg = st.rect.n_slices, st.rect.n_gamma, st.rect.dgamma
    B = to_np(st.rect.B).reshape(S, n).astype(np.float32)
    (i0, _), (i1, _) = numpy_picks(st.slices, alpha, True)
    want, runs, prev = np.zeros(beta.size), np.zeros(beta.size, int), np.zeros(beta.size, bool)
    for j in range(n):
        lo, hi = np.maximum(j * dg, g0), np.minimum((j + 1) * dg, g1)
        differ = ((B[i0, j] > beta.astype(np.float32)) != (B[i1, j] > beta.astype(np.float32))) \
            & (hi > lo)
        runs += differ & ~prev
        prev = differ
        gam = 0.5 * (hi - lo)[:, None] * XG + 0.5 * (hi + lo)[:, None]
        for c in range(3):
            kint = 0.5 * (hi - lo) * np.sum(WG * k_numpy(beta[:, None], gam,
                                                         st.sigma_t[c] * st.frame.D, st.g), 1)
            want += np.where(differ, SIGMA_S_I[c] / (st.frame.D * np.sin(beta)) * kint, 0.0)
    got = to_np(ins.mixed_mass)
    few = (runs > 0) & (runs <= RECORD_RUNS)
    assert few.sum() > 20 and np.all(got[runs == 0] == 0)
    assert np.allclose(got[few], want[few], rtol=2e-3, atol=1e-4 * want.max()), \
        np.max(np.abs(got[few] - want[few]) / want[few])


def test_chromatic_channels_differ(small_setup):
    st = Staged(small_setup("chromatic_back", 16), [0.5, 0.25, 0.1], -0.4)
    assert st.tables.channels == 3
    got = to_np(st.integrate().radiance) / SIGMA_S_I
    lit = got[:, 0] > 0
    assert np.all(got[lit, 0] < got[lit, 2])                  # red is extinguished most


def test_a_light_hidden_behind_a_wall_on_the_view_axis_leaks_nothing():
    """A point light right behind a wall on the view axis: the pixels around its image see the
    wall, and the fog in front of it is in the wall's shadow: each within 1e-3 of the oracle's
    99th percentile of the oracle. Without ``short_segments`` the leaves' B lit the last leaf
    of these short segments: 3.1e-3 of it here, 0.086 in spot_window (pixel 47, 185)."""
    import mitsuba as mi
    from epi_scatter import Settings, render
    from validation.oracle import render_oracle
    wall = {"type": "cube", "bsdf": {"type": "diffuse"},
            "to_world": mi.ScalarTransform4f().scale([0.3, 0.3, 0.05])}
    setup = setup_of({"type": "scene", "light": point_light((0.0, 0.0, -4.0), 50.0), "wall": wall,
                      "camera": camera_dict((0.0, 0.0, 6.0), (0.0, 0.0, 0.0), fov=8, width=32,
                                            height=32, sigma_t=0.2, albedo=0.8)})
    ours = render(setup, Settings()).inscatter
    ref = render_oracle(setup, steps=512, shadow_epsilon=0.0).inscatter
    scale = np.percentile(ref, 99)
    near = np.zeros(ours.shape[:2], bool)
    near[12:20, 12:20] = True                      # within ~4 pixels of the light's image
    assert np.all(ref[near] == 0) and scale > 0
    assert np.abs(ours[near] - ref[near]).max() <= 1e-3 * scale, np.abs(ours[near]).max() / scale


def test_camera_at_the_light_in_a_thick_medium():
    """``inscatter_at_light`` counts the attenuation from each ray's start t0 (times
    exp(sigma_t t0), which the render's near-clip factor then leaves at 1): at sigma_t t0 = 50
    the integrand exp(-2 sigma_t t) underflowed float32 (e^-100) when counted from the camera.
    Against Gauss-Legendre in t on panels graded from t0 (numpy float64): within 1e-4."""
    from epi_scatter.lights.point import PointLight
    from epi_scatter.radiance import inscatter_at_light
    from epi_scatter.scene import Medium
    from validation.oracle import hg_phase
    sigma, g, t0, t1 = 5000.0, 0.4, 0.01, 2.0
    med = Medium(np.full(3, sigma), np.full(3, 0.5), g)
    light = PointLight("lamp", np.zeros(3), np.full(3, 3.0))
    got = np.asarray(inscatter_at_light(light, med, mi.Vector3f(0.0, 0.0, 1.0), mi.Float(t0),
                                        mi.Float(t1)))[:, 0]
    x, w = np.polynomial.legendre.leggauss(16)
    edges = t0 + np.concatenate([[0.0], np.geomspace(1e-3, 1e3, 61) / sigma])
    lo, hi = edges[:-1, None], np.minimum(edges[1:, None], t1)
    t = 0.5 * (hi - lo) * x + 0.5 * (hi + lo)
    ref = 0.5 * 3.0 * sigma * float(hg_phase(np.array(-1.0), g)) * float(np.sum(
        0.5 * (hi - lo) * w * np.exp(-sigma * (2 * t - t0)) / t ** 2))
    assert np.allclose(got, ref, rtol=1e-4, atol=0), (got, ref)
