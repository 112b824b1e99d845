"""epi_scatter.envelope: the table-error figure against the oracle, its quadrature against the
brute-force t-quadrature, and the "table error" warning: it bites on settings and scenes
outside the envelope and stays silent at the defaults (the bundled scenes:
tests/test_accuracy.py)."""
import math

import numpy as np
import pytest

from conftest import camera_dict, floor_dict, point_light, scene_dict, setup_of, spot_light
from epi_scatter import Settings, envelope, render
from validation.oracle import inscatter_brute_force, render_oracle


def test_floored_relmse():
    ref = np.array([[1.0, 2.0, 0.0, np.nan]])
    assert envelope.floored_relmse(ref.copy(), ref) == 0.0
    S = np.percentile([1.0, 2.0, 0.0], 99)
    want = np.mean([0.01 / (1 + 0.01 * S * S), 0.0, 0.04 / (0.01 * S * S)])
    got = envelope.floored_relmse(np.array([[1.1, 2.0, 0.2, 5.0]]), ref)
    assert got == pytest.approx(want, rel=1e-12)          # the NaN reference left out
    assert envelope.floored_relmse(np.array([[np.inf, 2.0, 0.0, 0.0]]), ref) == math.inf
    tiny = np.full((1, 3), 1e-39)                          # below float32's normal range
    assert envelope.floored_relmse(np.zeros((1, 3)), tiny) == 0.0


def test_unshadowed_matches_brute_force(rng):
    """``unshadowed`` (graded Gauss-Legendre) against ``inscatter_brute_force`` (20000 steps)
    on rays toward, past and away from the light, a finite and an infinite end."""
    C, L = np.zeros(3), np.array([0.3, 0.8, -2.0])
    w = rng.normal(size=(6, 3))
    w[0] = L / np.linalg.norm(L) + [0.01, 0, 0]
    w /= np.linalg.norm(w, axis=1)[:, None]
    t0 = np.full(6, 0.01)
    t1 = np.array([3.0, 5.0, 1.0, 7.0, 2.0, 4.0])
    sig_t, sig_s, I, g = np.array([0.4, 0.6, 0.9]), np.array([0.3, 0.5, 0.7]), 10.0, 0.6
    got = envelope.unshadowed(C, L, w, t0, t1, sig_s * I, sig_t, g)
    for i in range(6):
        want = inscatter_brute_force(C + t0[i] * w[i], w[i], t1[i] - t0[i], L, np.full(3, I),
                                     sig_t, sig_s, g, n=20_000)
        assert got[:, i] == pytest.approx(np.asarray(want), rel=1e-4)
    sky = envelope.unshadowed(C, L, w[1:2], t0[:1], np.array([np.inf]), sig_s * I, sig_t, g)
    far = envelope.unshadowed(C, L, w[1:2], t0[:1], np.array([60.0]), sig_s * I, sig_t, g)
    assert sky[:, 0] == pytest.approx(far[:, 0], rel=1e-9)   # exp(-sigma_t 60) is nothing



def test_unshadowed_launch_matches_quadrature(rng):
    """``unshadowed_launch`` (one Dr.Jit launch, the ends in their known order) is
    ``unshadowed`` (numpy, sorted ends; itself against the brute force above) on random rays,
    one aimed at the light and one to the sky: 1e-12 relative, 1e-8 on the ray through the
    light's neighbourhood (its distance b to the light from a difference of close values)."""
    import mitsuba as mi
    C, L, n = np.array([0.1, -0.2, 0.3]), np.array([0.3, 0.8, -2.0]), 64
    w = rng.normal(size=(n, 3))
    w[0] = L - C
    w = (w / np.linalg.norm(w, axis=1)[:, None]).astype(np.float32).astype(np.float64)
    t0 = rng.uniform(0.0, 0.5, n).astype(np.float32).astype(np.float64)
    t1 = (t0 + rng.uniform(0.01, 50.0, n)).astype(np.float32).astype(np.float64)
    t1[1] = np.inf
    sig_t, sig_s_I, g = np.array([0.4, 0.6, 0.4]), np.array([3.0, 5.0, 7.0]), 0.6
    want = envelope.unshadowed(C, L, w, t0, t1, sig_s_I, sig_t, g)
    got = np.array([np.asarray(v) for v in envelope.unshadowed_launch(
        C, L, mi.Vector3f(*w.T), mi.Float(t0), mi.Float(t1), sig_s_I, sig_t, g)])
    assert np.all(want > 0)
    assert got[:, 1:] == pytest.approx(want[:, 1:], rel=1e-12)
    assert got[:, 0] == pytest.approx(want[:, 0], rel=1e-8)

def _fog(sigma_t, g=0.0, near_clip=None, light=(0.8, 1.2, 0.0), res=12):
    cam = camera_dict((0, 0, 6), (0, 0, 0), fov=50, width=res, height=res, sigma_t=sigma_t,
                      albedo=0.8, g=g, near_clip=near_clip)
    return setup_of(scene_dict(cam, point_light(light, 10.0)))


def _floored_against_oracle(result, setup):
    """The image's in-scatter floored relMSE (``envelope.floored_relmse``) against the oracle;
    with no occluder and at most SAMPLE_RAYS rays it is what the figure measures."""
    ref = render_oracle(setup, steps=2048, shadow_epsilon=0.0).inscatter
    ours, ref = (np.moveaxis(a.astype(np.float64), -1, 0).reshape(3, -1)
                 for a in (result.inscatter, ref))
    return envelope.floored_relmse(ours, ref)


@pytest.mark.parametrize("sigma_t, near_clip, light, settings", [
    (1.0, None, (0.8, 1.2, 0.0), Settings(rank=1)),            # a separable kernel
])
def test_table_error_bites(sigma_t, near_clip, light, settings):
    """Settings or a medium outside the envelope warn, naming a figure that is the image's
    relMSE against the oracle within 5 % (a separable kernel; the near-clip cases that still
    warn are in tests/test_pipeline.py); thin fog at the defaults does not warn."""
    setup = _fog(sigma_t, near_clip=near_clip, light=light)
    r = render(setup, settings)
    assert "table error" in r.warnings, r.warnings
    named = float(r.warnings["table error"].split("relMSE of ")[1].split()[0])
    want = _floored_against_oracle(r, setup)
    assert want > 10 * envelope.TABLE_RELMSE
    assert named == pytest.approx(want, rel=0.05)
    quiet = render(_fog(1.0, light=light), Settings())
    assert "table error" not in quiet.warnings, quiet.warnings


def test_a_thick_medium_in_front_of_the_near_clip_is_quiet_and_right():
    """sigma_t near = 10 at the defaults: the tables' rows start at the near clip
    (``lowrank.Start``), so nothing amplifies their error: no warning, and the image is within
    the README's 2e-4 of the oracle (it was 0.23, and warned, when the render multiplied the
    tables by exp(sigma_t start))."""
    setup = _fog(200.0, near_clip=0.05, light=(0.0, 0.01, 5.99))
    r = render(setup, Settings())
    assert "table error" not in r.warnings, r.warnings
    assert _floored_against_oracle(r, setup) <= envelope.TABLE_RELMSE


def _dense_spot(res=10):
    """A spot in fog of sigma_t 4 whose cone lights the rays only far from the camera, 4 to
    6 optical depths in: a dim stretch of each table row (a seed-0 lamps stress case's lamp,
    made grey)."""
    cam = camera_dict((1.45, 0.82, 7.35), (0, 0, 0), fov=50, width=res, height=res,
                      sigma_t=4.0, albedo=0.65, g=-0.3)
    return setup_of(scene_dict(cam, spot_light((2.35, 0.94, 3.14), (0.76, 0.98, 0.5), 26.0,
                                               44.0, 30.8), floor=floor_dict(5.0, -1.0)))


def test_weighted_table_error_bites():
    """The rank-4 tables are right over each whole row but not over the dim part that the
    spot's cone lights: the warning names a figure (the tables under the light's weights)
    that is the image's relMSE against the oracle within 5 %; at rank 16 the image is within
    the README's 2e-4 and the render silent. (Measured over the unweighted rows, the figure
    was below 2e-4 here: 3 seed-0 lamps stress cases were over their bound silently.)"""
    setup = _dense_spot()
    r = render(setup, Settings())
    named = float(r.warnings["table error"].split("relMSE of ")[1].split()[0])
    want = _floored_against_oracle(r, setup)
    assert want > 3 * envelope.TABLE_RELMSE
    assert named == pytest.approx(want, rel=0.05)
    fine = render(setup, Settings(rank=16))
    assert not fine.warnings and _floored_against_oracle(fine, setup) <= envelope.TABLE_RELMSE


def _pass_parts(result):
    """(frame, tables, rect, slices, per-ray stages, rays) of a one-light render's pass."""
    lr = next(iter(result.lights.values()))
    return (lr.parts["frame"], lr.parts["lowrank"], lr.parts["rectified"], lr.parts["slices"],
            lr.stages, result.parts["rays"])


@pytest.mark.parametrize("interpolate", [True, False])
def test_uniform_weights_are_the_unweighted_check(interpolate):
    """``weighted_values`` (panels cut evenly in gamma, weights per panel, the tables folded
    over every panel end) with every light ray of weight c is c times the unweighted check
    (two table reads, ``unshadowed``): the same tables and integral by another path (the
    quadratures on their two sets of panels agree to 1e-6, the tables' sums to 1e-5 of the
    image's scale in float32); with the slices interpolated or the nearest one picked (its
    weight a scalar 1: the check failed on it)."""
    import drjit as dr
    import mitsuba as mi
    from epi_scatter.rectify import Rectified
    r = render(_dense_spot(), Settings(rank=2))
    frame, tables, rect, slices, st, rays = _pass_parts(r)
    per_ray = [mi.Float(np.ravel(st[k]).astype(np.float32)) for k in
               ("beta", "alpha", "gamma_min", "gamma_max")]
    beta, alpha, g0, g1 = per_ray
    fog = (rays.start, rays.depth)
    sig_s_I = 4.0 * 0.65 * 26.0
    args = (frame, tables, sig_s_I, rays.direction, beta, g0, g1, 1e-6, (4.0,) * 3, -0.3, *fog)
    plain = envelope.table_check(*args)
    c = 0.375                          # exact in float32, as the map holds it
    flat = Rectified(rect.B, dr.full(mi.Float, c, dr.width(rect.B)), rect.n_slices,
                     rect.n_gamma, rect.dgamma)
    weighted = envelope.table_check(*args, weights=envelope.Weights(flat, slices, alpha,
                                                                   interpolate, 1e-3))
    assert np.array_equal(plain.core, weighted.core) and plain.ref.max() > 0
    np.testing.assert_allclose(weighted.ref, c * plain.ref, rtol=1e-6, atol=0)
    S = np.percentile(plain.ours, 99)
    np.testing.assert_allclose(weighted.ours, c * plain.ours, rtol=0, atol=1e-5 * S)
    np.testing.assert_allclose(weighted.floor, 1e-3 * c * plain.ref, rtol=1e-6)


def test_the_figure_is_the_image_s():
    """``table_relmse`` sums the passes (lights, channels) before the floored relMSE: a dim
    light whose tables are 50 % off alone is a small part of the image; but one off by more
    than its own in-scatter (``PASS_RELMSE``) warns, however dim; a ray within CORE of any
    light is left out; ``floor`` raises the scale."""
    ref = np.ones((3, 4))
    bright = envelope.TableCheck(ref * 100, ref * 100, np.zeros(4, bool), np.zeros((3, 4)))
    dim = envelope.TableCheck(ref * 0.5, ref, np.zeros(4, bool), np.zeros((3, 4)))
    assert envelope.table_relmse([dim]) > 0.2 > envelope.TABLE_RELMSE
    assert envelope.table_relmse([bright, dim]) == pytest.approx(
        envelope.floored_relmse(ref * 100.5, ref * 101), rel=1e-12)
    assert envelope.table_error([bright, dim]) == {} and envelope.table_error([dim])
    sun = bright._replace(ours=ref * 1e4, ref=ref * 1e4)      # a light without tables, say
    garbage = dim._replace(ours=ref * 3.0)       # off by twice its own in-scatter: warns
    assert envelope.table_relmse([sun, garbage]) < envelope.TABLE_RELMSE
    assert envelope.table_relmse([garbage]) > envelope.PASS_RELMSE
    assert "one light's alone" in envelope.table_error([sun, garbage])["table error"]
    core = dim._replace(ours=np.where([0, 0, 0, 1], 1e9, 0.5) * ref,
                        core=np.array([0, 0, 0, 1], bool))
    assert envelope.table_relmse([bright, core]) == pytest.approx(
        envelope.floored_relmse(ref[:, :3] * 100.5, ref[:, :3] * 101), rel=1e-12)
    floored = dim._replace(floor=ref * 1e3)
    want = envelope.floored_relmse(ref * 0.5, ref, 1e3)
    assert envelope.table_relmse([floored]) == pytest.approx(want, rel=1e-12)
    assert want < envelope.TABLE_RELMSE
    assert envelope.table_relmse([]) == 0.0


def test_a_light_without_tables_counts_in_the_scale():
    """``light_checks``: a light's passes' checks where it has tables; else (the sun, a camera
    at the light, exact tables) its in-scatter on the checked rays as both ours and ref, so
    that a bright sun keeps a dim lamp's table error in proportion; no light with tables:
    none (the figure is 0)."""
    import mitsuba as mi
    ins = mi.Color3f(*(mi.Float(np.arange(300, dtype=np.float32) + c) for c in (0, 1, 2)))
    sun = {"frame": None, "table check": None}
    tc = envelope.TableCheck(*np.zeros((2, 3, 100)), np.zeros(100, bool), np.zeros((3, 100)))
    lamp = {"r/table check": tc, "g/table check": tc}
    first, second, own = envelope.light_checks([(lamp, ins), (sun, ins)])
    assert first is tc and second is tc
    want = np.asarray(envelope.checked_rays(300))[None, :] + np.arange(3)[:, None]
    assert np.array_equal(own.ours, want) and np.array_equal(own.ref, want)
    assert not own.core.any() and not own.floor.any()
    assert envelope.light_checks([(sun, ins), (sun, ins)]) == []


def test_checked_rays_spread_over_rows_and_columns():
    """``checked_rays``: SAMPLE_RAYS distinct rays, ascending, all of a small image; on a
    256^2 image they fall in many columns and rows (every k-th ray, k = 512, took one
    column)."""
    small = np.asarray(envelope.checked_rays(100))
    assert np.array_equal(small, np.arange(100))
    idx = np.asarray(envelope.checked_rays(256 * 256))
    assert len(idx) == envelope.SAMPLE_RAYS and np.all(np.diff(idx) > 0) and idx[-1] < 256 ** 2
    assert len(np.unique(idx % 256)) > 64 and len(np.unique(idx // 256)) > 64


def _synthetic_sums(shadows, weight, F, rays=3, edges=False):
    """``visibility_sums`` of ``rays`` rays on [0, 1] with the given shadows ([a, b] pairs),
    weight function and antiderivative F (numpy-like on Dr.Jit arrays); ``edges``: the
    weight has edges."""
    import drjit as dr
    import mitsuba as mi

    def visible(ray, x, active):
        lit = mi.Bool(True)
        for a, b in shadows:
            lit &= ~((x > a) & (x < b))
        return lit, weight(x)

    def accumulator(ray):
        def accumulate(acc, x, coeff, active):
            return (dr.select(active, acc[0] + coeff * F(x), acc[0]),)
        return accumulate
    zeros, ones = dr.zeros(mi.Float, rays), dr.full(mi.Float, 1.0, rays)
    out, = envelope.visibility_sums(zeros, zeros, ones, visible, accumulator,
                                    lambda ray, sums: sums[0], 1, edges)
    return np.asarray(out)


def test_visibility_sums_integrate_the_traced_visibility():
    """``Int v dF`` against the exact integral: F(x) = x, shadows wider than a part (and one
    narrower, across a part's end) are found to a sub-part; a smooth weight is taken at the
    sides' middles; F(x) = x^3 puts the parts at equal F, so a shadow near x = 0 (where F
    hardly grows) that is narrower than an equal-x part is still whole; a shadow inside one
    part is missed (the documented limit)."""
    shadows = [(0.30, 0.31), (0.6, 0.7)]
    got = _synthetic_sums(shadows, lambda x: 1.0, lambda x: x)
    assert np.allclose(got, 0.89, atol=2.0 / (envelope.CHECK_PARTS * envelope.CHECK_SUBPARTS))
    smooth = _synthetic_sums(shadows, lambda x: 1.0 + x, lambda x: x)
    exact = 1.5 - (0.31 ** 2 - 0.3 ** 2) / 2 - 0.01 - (0.7 ** 2 - 0.6 ** 2) / 2 - 0.1
    assert np.allclose(smooth, exact, atol=1e-3)
    cubic = _synthetic_sums([(0.80, 0.805)], lambda x: 1.0, lambda x: x * x * x)
    assert np.allclose(cubic, 1.0 - (0.805 ** 3 - 0.8 ** 3), rtol=2e-3)
    inside = _synthetic_sums([(0.5001, 0.5002)], lambda x: 1.0, lambda x: x)
    assert np.allclose(inside, 1.0, atol=1e-6)


def test_visibility_sums_integrate_the_exact_kernel_over_the_lit_parts():
    """With a ``density``, ``visibility_sums`` also returns ``Int density`` over the lit sides
    of its parts (Gauss-Legendre): x^2 on [0, 1] with shadows on [0.3, 0.31] and [0.6, 0.7]
    is exact up to the edges' placement (a sub-part)."""
    import drjit as dr
    import mitsuba as mi
    shadows = [(0.30, 0.31), (0.6, 0.7)]

    def visible(ray, x, active):
        lit = mi.Bool(True)
        for a, b in shadows:
            lit &= ~((x > a) & (x < b))
        return lit, 1.0

    def accumulator(ray):
        def accumulate(acc, x, coeff, active):
            return (dr.select(active, acc[0] + coeff * x, acc[0]),)
        return accumulate
    zeros, ones = dr.zeros(mi.Float, 3), dr.full(mi.Float, 1.0, 3)
    _, exact = envelope.visibility_sums(zeros, zeros, ones, visible, accumulator,
                                        lambda ray, sums: sums[0], 1,
                                        density=lambda ray, x, on: [x * x] * 3)
    want = 1 / 3 - (0.31 ** 3 - 0.3 ** 3) / 3 - (0.7 ** 3 - 0.6 ** 3) / 3
    tol = 2.0 / (envelope.CHECK_PARTS * envelope.CHECK_SUBPARTS)
    assert all(np.allclose(np.asarray(v), want, atol=tol) for v in exact)


def test_visibility_sums_place_the_edges_of_a_weight():
    """A weight with steps (a texture's texels: 1 up to 0.3001, 5 up to 0.7001, 2 after, and
    a shadow on [0.6, 0.65]) inside parts: with ``edges`` each step is placed to a sub-part,
    as a shadow's edge is; without, a part holding a step takes the weight at its middle, off
    by up to a part's share of the step."""
    import drjit as dr

    def weight(x):
        return dr.select(x < 0.3001, 1.0, dr.select(x < 0.7001, 5.0, 2.0))
    exact = 0.3001 + 5 * (0.7001 - 0.3001 - 0.05) + 2 * (1 - 0.7001)
    tol = 5.0 / (envelope.EDGE_PARTS * envelope.CHECK_SUBPARTS)
    got = _synthetic_sums([(0.6, 0.65)], weight, lambda x: x, edges=True)
    assert np.allclose(got, exact, atol=tol)
    blind = _synthetic_sums([(0.6, 0.65)], weight, lambda x: x)
    assert np.abs(blind - exact).max() > 10 * tol


def test_visibility_rays_and_figure():
    """``visibility_rays``: the rays within HALO_PIXELS of the light's image (or its
    antipode), EDGE_RAYS of them and the disc's share of CHECK_RAYS, each standing for its
    share of that disc, as many of the
    others whose walk met mixed leaves (a band of columns), and the spread rays outside both
    standing for the rest: the weights sum to the image's rays.
    ``visibility_relmse``: an error on the halo rays only counts by the halo's share of the
    image, an error of every spread ray counts whole, each divided by the reference's square
    (the image with the pass's own term replaced by ``ref``: 0.9 here, where the image reads
    1 and ours 1.1 against a reference of 1); a ray with a non-finite reference counts as
    exact; drawn in proportion to ``mixed`` (a ray drawn twice taken once), an error whose
    square is in proportion to it is estimated exactly."""
    import drjit as dr
    import mitsuba as mi
    n, pixel = 100 * 100, 1e-3
    y, x = np.mgrid[:100, :100]
    beta = mi.Float((np.hypot(x - 30.0, y - 40.0) * pixel).ravel().astype(np.float32) + 2e-5)
    idx, weight = envelope.visibility_rays(beta, pixel)
    b = np.asarray(dr.gather(mi.Float, beta, idx))
    halo = b < envelope.HALO_PIXELS * pixel
    disc = int(np.sum(np.asarray(beta) < envelope.HALO_PIXELS * pixel))
    want = envelope.EDGE_RAYS + round(envelope.CHECK_RAYS * disc / n)   # and its spread share
    assert halo.sum() == want and np.allclose(weight[halo], disc / want)
    assert np.isclose(weight.sum(), n) and len(np.unique(np.asarray(idx))) == len(b)
    band = (x >= 70) & (x < 73)
    mixed = mi.UInt32(np.where(band, 3, 0).ravel().astype(np.uint32))
    idx3, weight3 = envelope.visibility_rays(beta, pixel, mixed)
    on = band.ravel()[np.asarray(idx3)]
    assert on.sum() == envelope.EDGE_RAYS and np.allclose(weight3[on], band.sum() / 64)
    assert np.isclose(weight3.sum(), n) and len(np.unique(np.asarray(idx3))) == len(idx3)
    image = mi.Color3f(*(dr.full(mi.Float, 1.0, n) for _ in range(3)))
    ones = np.ones((3, len(b)))
    bad_halo = envelope.VisibilityCheck(np.asarray(idx), weight, ones + 0.1 * halo, ones,
                                        0 * ones, ones)
    per = 0.01 / (0.9 ** 2 + envelope.RELMSE_EPS)    # (ours - ref)^2 / (R^2 + eps), S = 1
    assert np.isclose(envelope.visibility_relmse([bad_halo], image), disc / n * per, rtol=1e-6)
    bad_all = bad_halo._replace(ours=ones * 1.1)
    assert np.isclose(envelope.visibility_relmse([bad_all], image), per, rtol=1e-6)
    unknown = bad_all._replace(ref=np.where(halo, np.nan, ones))
    assert np.isclose(envelope.visibility_relmse([unknown], image), (n - disc) / n * per,
                      rtol=1e-6)
    m = np.where(band, 1 + (y * 7 + x) % 50, 0).ravel()    # drawn in proportion to mixed
    m[72] = 10 ** 5                                          # drawn many times, taken once
    idx4, weight4 = envelope.visibility_rays(beta, pixel, mi.UInt32(m.astype(np.uint32)))
    picked = m[np.asarray(idx4)] > 0
    assert picked.sum() < envelope.EDGE_RAYS and np.isclose(weight4[~picked].sum(), n - band.sum())
    d = 0.01 * np.sqrt(m[np.asarray(idx4)])     # an error whose square follows mixed: exact
    along = envelope.VisibilityCheck(np.asarray(idx4), weight4, np.ones((3, len(d))) + d,
                                     np.ones((3, len(d))), np.zeros((3, len(d))),
                                     np.ones((3, len(d))) + 2 * d)
    lit = 1.0 + 0.01 * np.sqrt(m).astype(np.float32)     # the image holds ours: R = ref = 1
    image = mi.Color3f(*(mi.Float(lit) for _ in range(3)))
    S = np.percentile(lit[envelope.checked_indices(n, envelope.SCALE_RAYS)], 99)
    assert np.isclose(envelope.visibility_relmse([along], image),
                      1e-4 * m.sum() / n / (1 + envelope.RELMSE_EPS * S ** 2), rtol=1e-5)
    lit = 1.0 - 0.01 * np.sqrt(m).astype(np.float32)     # ours - exact = -d, and R = 1 again
    image = mi.Color3f(*(mi.Float(lit) for _ in range(3)))
    S = np.percentile(lit[envelope.checked_indices(n, envelope.SCALE_RAYS)], 99)
    assert np.isclose(envelope.visibility_relmse([along], image, "exact"),
                      1e-4 * m.sum() / n / (1 + envelope.RELMSE_EPS * S ** 2), rtol=1e-5)


def test_figure_counts_a_ray_lit_where_the_reference_is_dark():
    """A checked ray that the render lights (1) and whose own light rays are blocked (0)
    counts as in the validation's relMSE, ``1 / eps`` at scale 1, not as ``1 / (1 + eps)``
    (as when the image, which holds the error, stood for the reference)."""
    import drjit as dr
    import mitsuba as mi
    n = 64
    image = mi.Color3f(*(dr.full(mi.Float, 1.0, n) for _ in range(3)))
    ours, ref = np.ones((3, 1)), np.zeros((3, 1))
    check = envelope.VisibilityCheck(np.array([5], np.uint32), np.array([1.0]), ours, ref,
                                     np.zeros((3, 1)), ref)
    assert np.isclose(envelope.visibility_relmse([check], image),
                      1.0 / envelope.RELMSE_EPS / n, rtol=1e-6)


def test_visibility_rays_hidden_stratum():
    """``hidden`` (rays in the arc of a shape between slices): EDGE_RAYS of them, each
    standing for its share, none of them among the spread rays; the weights still sum to the
    image's rays."""
    import mitsuba as mi
    n, pixel = 100 * 100, 1e-3
    y, x = np.mgrid[:100, :100]
    beta = mi.Float((np.hypot(x - 30.0, y - 40.0) * pixel).ravel().astype(np.float32) + 0.5)
    strip = ((x >= 10) & (x < 14)).ravel()                    # 400 rays, beyond the halo
    idx, weight = envelope.visibility_rays(beta, pixel, None, mi.Bool(strip))
    on = strip[np.asarray(idx)]
    assert on.sum() == envelope.EDGE_RAYS and np.allclose(weight[on], strip.sum() / 64)
    assert np.isclose(weight.sum(), n) and len(np.unique(np.asarray(idx))) == len(idx)
    assert np.allclose(weight[~on], (n - strip.sum()) / (~on).sum())
