"""epi_scatter.rectify: B[slice, gamma] against the numpy formula B = atan2(r sin g, D - r cos g)
with r from independent ray casting, the lit-iff-beta<B property, resample vs trace, spots."""
import math

import epi_scatter  # noqa: F401  (selects LLVM before drjit/mitsuba)
import mitsuba as mi
import numpy as np
import pytest

from conftest import (camera_dict, diffuse, floor_dict, point_light, scene_dict, setup_of,
                      to_np, trace_numpy_rays)
from epi_scatter.epipolar import make_frame, screen_slices
from epi_scatter.rectify import (chords_pay, light_rays, rectify, shape_gammas, shapes_gamma,
                                 trace_adaptive)
from epi_scatter.shadow_map import render_shadow_map

N_SLICES, N_GAMMA = 64, 128


def _prepare(setup, n_slices=N_SLICES):
    f = make_frame(setup.camera.origin, setup.light.position)
    sl = screen_slices(f, setup.camera, setup.scene.sensors()[0], n_slices)
    return f, sl, math.pi - sl.beta_range[0]


def brute_force(setup, f, sl, n_gamma, gamma_range):
    """numpy: alpha, gamma, directions, traced r and B of every rectified light ray."""
    alpha = sl.alphas
    gamma = (np.arange(n_gamma) + 0.5) * gamma_range / n_gamma
    A, G = np.meshgrid(alpha, gamma, indexing="ij")
    A, G = A.ravel(), G.ravel()
    e = np.cos(A)[:, None] * f.e1 + np.sin(A)[:, None] * f.e2
    d = -np.cos(G)[:, None] * f.a + np.sin(G)[:, None] * e
    r = trace_numpy_rays(setup.scene, f.L, d)
    rr = np.where(np.isfinite(r), r, 0.0)
    B = np.where(np.isfinite(r), np.arctan2(rr * np.sin(G), f.D - rr * np.cos(G)), np.inf)
    return A, G, d, r, B


def _equal(a, b, tol):
    with np.errstate(invalid="ignore"):
        return (a == b) | (np.abs(a - b) <= tol)


@pytest.mark.parametrize("stem", ["shafts_point", "light_behind", "colonnade"])
def test_trace_matches_brute_force(small_setup, stem):
    setup = small_setup(stem, 16)
    f, sl, gr = _prepare(setup)
    rect = rectify(f, sl, N_GAMMA, gr, setup.light, setup.scene)
    assert (rect.n_slices, rect.n_gamma) == (N_SLICES, N_GAMMA)
    assert rect.dgamma == pytest.approx(gr / N_GAMMA) and rect.weight is None
    A, G, d, r, B = brute_force(setup, f, sl, N_GAMMA, gr)
    np.testing.assert_allclose(to_np(light_rays(f, sl, N_GAMMA, gr)[0]), d, atol=2e-6)
    got = to_np(rect.B)
    same = _equal(got, B, 1e-4)
    # float32 vs float64 directions differ only on silhouettes; measured >= 99.9 % equal
    assert same.mean() >= 0.995, f"{(~same).sum()} of {same.size} entries differ"
    assert np.isfinite(B).mean() > 0.2 and np.isinf(B).mean() > 0.05   # both kinds present
    # geometry: the camera sees the occluder X = L + r d under the view angle B
    fin = np.isfinite(r) & same
    X = f.L + r[fin, None] * d[fin]
    v = X - f.C
    beta_x = np.arctan2(np.linalg.norm(np.cross(v, f.a), axis=1), v @ f.a)
    np.testing.assert_allclose(got[fin], beta_x, atol=2e-4)


def _adaptive(setup, f, sl, n, gr, limit=None):
    """``trace_adaptive`` (whatever ``chords_pay`` and the share of free intervals say) as
    numpy, and its count of rays."""
    B, traced = trace_adaptive(setup.scene, f, sl, n, gr, limit, min_free=0.0)
    return to_np(B), traced


@pytest.mark.parametrize("stem", ["shafts_point", "light_behind", "colonnade", "spot_window",
                                  "facing_light"])
def test_adaptive_trace_matches_brute_force(small_setup, stem):
    """The chords over free intervals, every ray traced in the others (``trace_adaptive``):
    the B of tracing every light ray (to 1e-4 rad; the chords are float32), as close to the
    brute force, with fewer rays; the cells beyond a slice's gamma limit stay +inf. (A spot's
    rays of weight 0, -inf in ``rectify``, are left out.)"""
    setup = small_setup(stem, 16)
    f, sl, gr = _prepare(setup)
    n = 4 * N_GAMMA
    full = rectify(f, sl, n, gr, setup.light, setup.scene)
    got, traced = _adaptive(setup, f, sl, n, gr)
    lit = np.ones(full.B.shape[0], bool) if full.weight is None else to_np(full.weight) > 0
    got, want, B = got[lit], to_np(full.B)[lit], brute_force(setup, f, sl, n, gr)[4][lit]
    assert _equal(got, want, 1e-4).mean() >= 0.9995
    assert _equal(got, B, 1e-4).mean() >= _equal(want, B, 1e-4).mean() - 5e-4
    assert traced < full.traced == sl.count * n
    limit = mi.Float(np.linspace(0.2, 1.0, sl.count) * gr)
    cut = _adaptive(setup, f, sl, n, gr, limit)[0].reshape(sl.count, n)
    ref = to_np(rectify(f, sl, n, gr, setup.light, setup.scene, limit).B).reshape(sl.count, n)
    start = np.arange(n) * gr / n
    beyond = start[None, :] >= to_np(limit)[:, None]
    assert np.all(np.isinf(cut[beyond])) and beyond.mean() > 0.2
    keep = ~beyond & lit.reshape(sl.count, n)
    assert _equal(cut[keep], ref[keep], 1e-4).mean() >= 0.9995


@pytest.mark.parametrize("stem, pays", [("facing_light", True), ("shafts_point", False),
                                        ("spot_window", False), ("colonnade", False)])
def test_chords_pay_where_the_scene_has_few_shapes_and_a_curved_one(small_setup, stem, pays):
    """``chords_pay``: facing_light (12 shapes, cylinders) takes the chords; shafts_point and
    spot_window (meshes and a rectangle) and colonnade (110 shapes) trace every light ray.
    ``rectify`` at step 4 follows it (``Rectified.chords``), at step 1 never takes chords."""
    setup = small_setup(stem, 16)
    f, sl, gr = _prepare(setup, 16)
    assert chords_pay(setup.scene) == pays
    rect = rectify(f, sl, 256, gr, setup.light, setup.scene, step=4)
    assert rect.chords == pays and (rect.traced < sl.count * 256) == pays
    assert not rectify(f, sl, 256, gr, setup.light, setup.scene).chords


@pytest.mark.parametrize("stem, free", [("facing_light", True), ("colonnade", False)])
def test_adaptive_trace_declines_where_few_intervals_are_free(small_setup, stem, free):
    """``trace_adaptive`` returns None where fewer than ``CHORD_MIN_FREE`` of the intervals
    are free of other boxes (``free_intervals``): colonnade's 110 boxes leave 0.27 of them
    free here (``rectify`` then traces every light ray), facing_light 0.65."""
    from epi_scatter.rectify import COARSE, CHORD_MIN_FREE, free_intervals
    setup = small_setup(stem, 16)
    f, sl, gr = _prepare(setup)
    n = 4 * N_GAMMA
    one = to_np(free_intervals(setup.scene, f, sl, gr / n, COARSE, n // COARSE)[0])
    assert (one.mean() >= CHORD_MIN_FREE + 0.1) if free else (one.mean() < CHORD_MIN_FREE - 0.1)
    assert (trace_adaptive(setup.scene, f, sl, n, gr) is not None) == free


def _boxes_room(rng, count=6, size=(0.05, 0.6), around=False):
    """A floor, ``count`` random rotated cubes around the light (half sizes in ``size``) and
    (``around``) a box around the light."""
    T = mi.ScalarTransform4f()
    shapes = {"floor": floor_dict()}
    if around:
        shapes["around"] = {"type": "cube", "bsdf": diffuse(),
                            "to_world": T.translate([0.1, 2.0, -0.1]).scale(0.3)}
    for i in range(count):
        shapes[f"box{i}"] = {"type": "cube", "bsdf": diffuse(), "to_world": T.translate(
            list(rng.uniform([-2, 0.2, -2], [2, 3, 2]))).rotate(list(rng.normal(size=3)),
            float(rng.uniform(0, 90))).scale(list(rng.uniform(*size, 3)))}
    return setup_of(scene_dict(camera_dict((0, 1.5, 4), (0, 0.5, 0)), point_light((0, 2, 0)),
                               **shapes))


def test_shape_gammas_bound_the_light_rays_that_meet_each_box(rng):
    """Brute force: 4096 light rays per slice against each bounding box (numpy slab test):
    every gamma whose ray meets the box lies in [lo, hi], and [lo, hi] is not much wider than
    those gammas: by at most two ray spacings in the median and 0.01 rad in all (the box is
    grown by 1e-5 of its diagonal, which a slice plane at a grazing angle to a face widens)."""
    setup = _boxes_room(rng, around=True)
    f, sl, _ = _prepare(setup, 48)
    lo, hi = (to_np(v).reshape(-1, sl.count) for v in shape_gammas(setup.scene, f, sl))
    gamma = (np.arange(4096) + 0.5) * math.pi / 4096
    e = np.cos(sl.alphas)[:, None] * f.e1 + np.sin(sl.alphas)[:, None] * f.e2
    d = -np.cos(gamma)[None, :, None] * f.a + np.sin(gamma)[None, :, None] * e[:, None, :]
    excess = []
    for m, shape in enumerate(setup.scene.shapes()):
        bb = shape.bbox()
        b0, b1 = (np.ravel(np.asarray(v, np.float64)) - f.L for v in (bb.min, bb.max))
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = b0 / d, b1 / d
        near = np.max(np.where(d != 0, np.minimum(t0, t1), -np.inf), axis=2)
        far = np.min(np.where(d != 0, np.maximum(t0, t1), np.inf), axis=2)
        slab = np.all((d != 0) | ((b0 <= 0) & (b1 >= 0)), axis=2)
        hit = slab & (near <= far) & (far >= 0)           # (slice, gamma): the ray meets it
        for i in range(sl.count):
            g = gamma[hit[i]]
            if g.size:
                assert lo[m, i] - 1e-5 <= g.min() and g.max() <= hi[m, i] + 1e-5
                excess += [g.min() - lo[m, i], hi[m, i] - g.max()]
            else:
                assert lo[m, i] > hi[m, i] or hi[m, i] - lo[m, i] <= 0.01
    assert np.all(lo[1] == 0) and np.all(hi[1] == np.float32(math.pi))   # the box around L
    assert len(excess) > 4 * sl.count
    assert np.median(excess) <= 4 * gamma[0] and np.max(excess) <= 0.01


@pytest.mark.parametrize("distance", [8.0, 40.0, 3000.0])
def test_shapes_gamma_bounds_every_light_ray_that_meets_a_shape(rng, distance):
    """Brute force: 20000 light rays from a light ``distance`` away at angles from L -> C
    beyond ``shapes_gamma`` (up to 1.5 x it) all miss every shape; at angles below it some
    hit; a light inside the scene's box gives pi."""
    room = _boxes_room(rng)
    cam = np.array([0.0, 1.5, 4.0])
    for _ in range(3):
        u = rng.normal(size=3)
        L = np.array([0.0, 1.5, 0.0]) + distance * u / np.linalg.norm(u)
        f = make_frame(cam, L)
        g = shapes_gamma(room.scene, f)
        assert 0 < g < 0.5 * math.pi
        n = 20000
        ang = g * rng.uniform(0.0, 1.5, n)
        phi = rng.uniform(0, 2 * math.pi, n)
        d = (-np.cos(ang)[:, None] * f.a + np.sin(ang)[:, None]
             * (np.cos(phi)[:, None] * f.e1 + np.sin(phi)[:, None] * f.e2))
        hit = np.isfinite(trace_numpy_rays(room.scene, L, d))
        assert not np.any(hit & (ang > g * (1 + 1e-6)))
        assert np.any(hit)
    assert shapes_gamma(room.scene, make_frame(cam, (0.0, 1.0, 0.0))) == math.pi


def test_adaptive_trace_takes_long_chords_only_where_free(rng):
    """Among random boxes, ``trace_adaptive`` (coarse intervals of ``COARSE`` samples free of
    other boxes take one chord over the floor, or over nothing) gives the B of tracing every
    light ray, and traces fewer rays. The boxes are small: many lie wholly between two rays
    of the first fan (one chord over the floor would miss them)."""
    from epi_scatter.rectify import COARSE
    setup = _boxes_room(rng, 40, (0.02, 0.08))
    f, sl, gr = _prepare(setup, 48)
    n = 1024
    assert COARSE < n
    full = to_np(rectify(f, sl, n, gr, setup.light, setup.scene).B)
    got, traced = _adaptive(setup, f, sl, n, gr)
    assert _equal(got, full, 1e-4).mean() >= 0.9995
    assert traced < 0.7 * sl.count * n


def _bar_room(width=None):
    """A floor lit by a point light 2 above it, and (``width``) a bar 1 below the light across
    the slices, ``width`` wide (a cube mesh, another shape than the floor)."""
    shapes = {"floor": floor_dict()}
    if width:
        T = mi.ScalarTransform4f()
        shapes["bar"] = {"type": "cube", "bsdf": diffuse(),
                         "to_world": T.translate([0.0, 1.0, 0.2]).scale([3.0, 0.02, width / 2])}
    return setup_of(scene_dict(camera_dict((0, 1.5, 4), (0, 0.5, 0)), point_light((0, 2, 0)),
                               **shapes))


@pytest.mark.parametrize("width", [0.3, 0.02])
def test_adaptive_trace_finds_every_occluder(width):
    """``trace_adaptive`` with 256 samples over ~2.6 rad: a bar 0.3 wide (0.3 rad from the
    light) and a bar 0.02 wide (~2 samples, which a chord between two traced rays on the floor
    would miss) both get the exact B of every light ray that hits them: the interval around
    the bar meets its bounding box, so every ray of it is traced. With a gamma limit of 0
    nothing is traced and every entry is +inf."""
    setup, bare = _bar_room(width), _bar_room()
    f, sl, gr = _prepare(setup, 32)
    exact = to_np(rectify(f, sl, 256, gr, setup.light, setup.scene).B)
    got, traced = _adaptive(setup, f, sl, 256, gr)
    floor = to_np(rectify(f, sl, 256, gr, bare.light, bare.scene).B)
    bar = ~_equal(exact, floor, 1e-4)                  # the light rays that hit the bar
    assert bar.sum() >= 16
    assert _equal(got, exact, 1e-4).all() and traced < sl.count * 256
    none, traced = _adaptive(setup, f, sl, 256, gr, mi.Float(np.zeros(sl.count)))
    assert np.all(np.isinf(none)) and traced == 0        # every ray beyond the limit


def test_lit_iff_beta_below_B(small_setup, rng):
    """A medium point at distance s along a light ray is lit (s < r) iff its view angle < B."""
    setup = small_setup("shafts_point", 16)
    f, sl, gr = _prepare(setup, 32)
    A, G, d, r, B = brute_force(setup, f, sl, 64, gr)
    s = rng.uniform(0, 1.5, (8, r.size)) * np.where(np.isfinite(r), r, 20.0)
    X = f.L + s[..., None] * d
    v = X - f.C
    beta = np.arctan2(np.linalg.norm(np.cross(v, f.a), axis=-1), v @ f.a)
    lit = s < r
    away = np.abs(s - np.where(np.isfinite(r), r, np.inf)) > 1e-6 * (1 + s)
    assert np.array_equal((beta < B)[away], lit[away])
    assert 0.2 < lit.mean() < 0.9


def test_resample_agrees_with_trace_except_near_discontinuities(small_setup):
    """Nearest-texel resampling of a 1024^2 cube map vs exact tracing, shafts_point.

    Measured (128 slices x 256 gamma samples): 94.5 % of all entries
    within 1e-3 rad (the rest: grazing floors, where one texel spans a long range of r, and the
    slats' edges), 99.98 % of the 'smooth' entries (B varies by < 0.01 rad over the 3x3
    neighbourhood), 0.07 % hit/miss mismatches, median |dB| 1.3e-4 rad.
    """
    setup = small_setup("shafts_point", 16)
    f, sl, gr = _prepare(setup, 128)
    tr = to_np(rectify(f, sl, 256, gr, setup.light, setup.scene).B).reshape(128, 256)
    sm = render_shadow_map(setup.scene, setup.light, 1024)
    rs = to_np(rectify(f, sl, 256, gr, setup.light, sm).B).reshape(128, 256)
    same = _equal(tr, rs, 1e-3)
    code = np.where(np.isfinite(tr), tr, 10.0)                # inf: far from any finite B
    P = np.pad(code, 1, mode="edge")
    nb = np.stack([P[1 + i:129 + i, 1 + j:257 + j] for i in (-1, 0, 1) for j in (-1, 0, 1)])
    smooth = nb.max(0) - nb.min(0) < 0.01
    assert smooth.mean() > 0.5
    assert same[smooth].mean() >= 0.999
    assert same.mean() >= 0.94
    assert (np.isinf(tr) != np.isinf(rs)).mean() <= 0.002
    fin = np.isfinite(tr) & np.isfinite(rs)
    assert np.median(np.abs(tr[fin] - rs[fin])) < 5e-4


def test_resample_point_light_at_low_res_is_coarser(small_setup):
    """Sanity of the comparison above: a 64^2 map agrees much less (it can fail)."""
    setup = small_setup("shafts_point", 16)
    f, sl, gr = _prepare(setup, 32)
    tr = to_np(rectify(f, sl, 128, gr, setup.light, setup.scene).B)
    coarse = to_np(rectify(f, sl, 128, gr, setup.light,
                           render_shadow_map(setup.scene, setup.light, 64)).B)
    fine = to_np(rectify(f, sl, 128, gr, setup.light,
                         render_shadow_map(setup.scene, setup.light, 1024)).B)
    assert _equal(tr, coarse, 1e-3).mean() < _equal(tr, fine, 1e-3).mean() - 0.1


@pytest.mark.parametrize("mode", ["trace", "resample"])
def test_spot_weight_and_minus_inf(small_setup, mode):
    setup = small_setup("spot_window", 16)
    f, sl, gr = _prepare(setup, 48)
    src = setup.scene if mode == "trace" else render_shadow_map(setup.scene, setup.light, 512)
    rect = rectify(f, sl, N_GAMMA, gr, setup.light, src)
    assert rect.weight is not None
    w, B = to_np(rect.weight), to_np(rect.B)
    A, G, d, r, Bref = brute_force(setup, f, sl, N_GAMMA, gr)
    ref_w = setup.light.falloff(d @ setup.light.axis)
    np.testing.assert_allclose(w, ref_w, atol=5e-4)
    assert np.all(np.isneginf(B) == (w <= 0))
    assert np.any(w == 0) and np.any(w == 1) and np.any((w > 0) & (w < 1))
    if mode == "trace":
        ok = w > 0
        assert _equal(B[ok], Bref[ok], 1e-4).mean() >= 0.995
