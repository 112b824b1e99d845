"""The single-scattering oracle: closed forms, brute force, Mitsuba conventions, volpath."""
import dataclasses
import types

import epi_scatter  # noqa: F401  (LLVM + variant first)
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from conftest import SCENE_DIR
from epi_scatter.scene import load_scene
from validation import metrics
from validation.agreement import compare, light_core_mask, simple_scene
from validation.ground_truth import volpath_integrator
from validation.oracle import (_average, _spot_weight, camera_rays, fibonacci_nearest, lattice_offsets,
                               refine_flags, hg_phase, inscatter_brute_force,
                               mitsuba_shadow_epsilon, render_oracle, subpixel_offsets)


def _rays_np(setup):
    n = setup.camera.width * setup.camera.height
    ray = camera_rays(setup, np.arange(n), np.full(n, 0.5), np.full(n, 0.5))
    o = np.array(ray.o, dtype=np.float64).reshape(3, -1).T
    d = np.array(ray.d, dtype=np.float64).reshape(3, -1).T
    return o, d / np.linalg.norm(d, axis=1, keepdims=True), np.array(ray.maxt, dtype=np.float64)


def _no_occluder(res=8, **kw):
    kw.setdefault("reflectance", None)
    return load_scene(simple_scene(res=res, **kw))


# --- Mitsuba conventions ------------------------------------------------------------------------

@pytest.mark.parametrize("g", [0.6, -0.4, 0.0])
def test_hg_matches_mitsuba_plugin(g):
    """rho(theta) with cos(theta) = dot(w, dir_to_light) = -dot(mei.wi, wo) is Mitsuba's hg."""
    phase = mi.load_dict({"type": "hg", "g": g})
    rng = np.random.default_rng(1)
    w = rng.normal(size=(64, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    to_l = rng.normal(size=(64, 3))
    to_l /= np.linalg.norm(to_l, axis=1, keepdims=True)
    mei = dr.zeros(mi.MediumInteraction3f, 64)
    mei.wi = mi.Vector3f(-w.T.astype(np.float32))           # towards the camera
    mei.sh_frame = mi.Frame3f(mei.wi)
    val, _ = phase.eval_pdf(mi.PhaseFunctionContext(None), mei, mi.Vector3f(to_l.T.astype(np.float32)))
    ours = hg_phase(np.sum(w * to_l, 1), g)
    np.testing.assert_allclose(np.array(val, dtype=np.float64)[0], ours, rtol=2e-5)
    # forward scattering (light straight ahead of the camera) is the peak for g > 0
    if g > 0:
        assert hg_phase(1.0, g) > hg_phase(-1.0, g)


def test_shadow_epsilon_is_mitsubas():
    it = dr.zeros(mi.Interaction3f)
    it.p = mi.Point3f(0, 0, 0)
    ray = it.spawn_ray_to(mi.Point3f(0, 0, 10))
    assert float(ray.maxt[0]) == pytest.approx(10 * (1 - mitsuba_shadow_epsilon()), rel=1e-6)


# --- closed forms and brute force ---------------------------------------------------------------

def test_sigma_t_zero_closed_form():
    """sigma_t = 0: L_in = sigma_s I gamma_max / (4 pi D sin beta) (docs/design.md §2), exactly."""
    setup = _no_occluder(res=8, light="point", g=0.0, light_in_view=True, near_clip=1e-6,
                         far_clip=1e7)
    sig_s = np.array([0.1, 0.2, 0.3])
    medium = types.SimpleNamespace(sigma_t=np.zeros(3), sigma_s=sig_s, g=0.0)
    img = render_oracle(dataclasses.replace(setup, medium=medium), steps=64)
    o, d, tmax = _rays_np(setup)
    to_l = setup.light.position - o
    D = np.linalg.norm(to_l, axis=1)
    cos_b = np.sum(d * to_l, 1) / D
    sin_b = np.linalg.norm(np.cross(d, to_l), axis=1) / D
    beta = np.arctan2(sin_b, cos_b)
    gmax = np.arctan2(tmax * sin_b, D - tmax * cos_b)
    assert np.allclose(gmax, np.pi - beta, atol=1e-5)      # far clip 1e7: the sky limit
    want = sig_s[None, :] * setup.light.intensity[None, :] * (np.pi - beta)[:, None] / (
        4 * np.pi * D * sin_b)[:, None]
    np.testing.assert_allclose(img.inscatter.reshape(-1, 3), want, rtol=1e-5)
    assert np.all(img.surface == 0)


@pytest.mark.parametrize("light,g", [("point", 0.0), ("point", 0.7), ("spot", 0.3)])
def test_inscatter_matches_brute_force_in_t(light, g):
    """No occluder, sigma_t > 0: gamma quadrature == fine numpy quadrature in t."""
    setup = _no_occluder(res=6, light=light, g=g, sigma_t=0.3, light_in_view=True)
    img = render_oracle(setup, steps=1024, shadow_epsilon=0.0)
    o, d, tmax = _rays_np(setup)
    lt = setup.light
    falloff = None if lt.kind == "point" else (lambda u: lt.falloff(u @ lt.axis))
    for i in (0, 7, 14, 21, 35):
        bf = inscatter_brute_force(o[i], d[i], tmax[i], lt.position, lt.intensity,
                                   setup.medium.sigma_t, setup.medium.sigma_s, g, falloff)
        np.testing.assert_allclose(img.inscatter.reshape(-1, 3)[i], bf, rtol=2e-5)


def test_convergence_with_steps():
    """Smooth integrand (no occluder): midpoint error falls ~ steps^-2."""
    setup = _no_occluder(res=4, light="point", g=0.5, sigma_t=0.5, light_in_view=True)
    o, d, tmax = _rays_np(setup)
    lt, med = setup.light, setup.medium
    ref = np.array([inscatter_brute_force(o[i], d[i], tmax[i], lt.position, lt.intensity,
                                          med.sigma_t, med.sigma_s, med.g) for i in range(16)])
    err = []
    for steps in (8, 32, 128):
        img = render_oracle(setup, steps=steps, shadow_epsilon=0.0).inscatter.astype(np.float64)
        err.append(np.max(np.abs(img.reshape(-1, 3) / ref - 1)))
    assert err[1] < err[0] / 8 and err[2] < err[1] / 8, err


def test_steps_converge_with_occluder():
    setup = load_scene(simple_scene(res=8, light="spot"))
    a = render_oracle(setup, steps=256).inscatter
    b = render_oracle(setup, steps=4096).inscatter
    np.testing.assert_allclose(a, b, rtol=2e-2, atol=1e-3 * float(b.max()))


def test_surface_term_closed_form():
    """Albedo 0: pixel = exp(-sigma_t t) R/pi cos I/d^2 exp(-sigma_t d (1 - eps)) on the floor."""
    setup = load_scene(simple_scene(res=8, light="point", albedo=0.0, occluder=False))
    img = render_oracle(setup, steps=8)
    assert np.all(img.inscatter == 0)
    o, d, _ = _rays_np(setup)
    t = (-1.0 - o[:, 1]) / d[:, 1]                   # floor y = -1
    p = o + t[:, None] * d
    hit = (t > 0) & (np.abs(p[:, 0]) < 6) & (np.abs(p[:, 2]) < 6)
    to_l = setup.light.position - p
    dist = np.linalg.norm(to_l, axis=1)
    cos = to_l[:, 1] / dist
    sig = setup.medium.sigma_t[0]
    eps = mitsuba_shadow_epsilon()
    want = 0.5 / np.pi * cos * 30 / dist ** 2 * np.exp(-sig * (t + dist * (1 - eps)))
    want = np.where(hit, want, 0.0)
    np.testing.assert_allclose(img.surface[..., 0].ravel(), want, rtol=2e-5, atol=1e-7)


def test_no_medium_surfaces_only():
    d = simple_scene(res=8, light="point", occluder=False)
    del d["fog"], d["sensor"]["medium"]
    setup = load_scene(d)
    assert setup.medium is None
    img = render_oracle(setup, steps=8)
    assert np.all(img.inscatter == 0) and img.surface.max() > 0
    np.testing.assert_array_equal(img.full, img.surface)


def test_spot_weight_matches_light_falloff():
    """The Dr.Jit spot weight is ``Light.falloff`` (linear in the angle, Mitsuba 3.9)."""
    setup = _no_occluder(res=6, light="spot", g=0.0, sigma_t=0.3, light_in_view=True)
    cos = np.cos(np.linspace(0, np.pi, 181))
    ours = _spot_weight(setup.light, mi.Float64(cos)).numpy()
    np.testing.assert_allclose(ours, setup.light.falloff(cos), atol=1e-12)
    assert ours[0] == 1 and ours[-1] == 0


def test_subpixels_and_refine_are_averages():
    setup = load_scene(simple_scene(res=6, light="spot"))
    px = render_oracle(setup, steps=64, subpixels=1)
    aa = render_oracle(setup, steps=64, subpixels=4, surface_subpixels=8, refine=2)
    assert aa.refined_pixels["surface"] > 0
    # averages stay within the range of the pixel-centre image
    assert aa.full.mean() == pytest.approx(px.full.mean(), rel=0.2)
    assert subpixel_offsets(2) == [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)]
    with pytest.raises(ValueError):
        render_oracle(setup, steps=0)
    with pytest.raises(ValueError):
        subpixel_offsets(0)


def test_lattice_offsets_resolve_rows_and_columns():
    assert fibonacci_nearest(256) == 233 and fibonacci_nearest(4096) == 4181
    pts = lattice_offsets(233)
    for axis in (0, 1):
        np.testing.assert_allclose(np.sort(pts[:, axis]), (np.arange(233) + 0.5) / 233)
    with pytest.raises(ValueError):
        lattice_offsets(100)


def test_refine_flags_sees_edges_between_subsamples():
    """A smooth ramp is not flagged; a step exactly on a pixel border (invisible to every
    sub-sample) flags the two pixels that share the border; an in-pixel edge flags its pixel."""
    H = W = 6
    x = np.arange(W, dtype=float)
    img = np.repeat((1.0 + 0.1 * x)[None, :, None], H, 0).repeat(3, 2)
    slope = np.zeros((H, W, 2, 3))
    slope[..., 0, :] = 0.1
    resid = np.zeros((H, W, 3))
    assert not refine_flags(img, resid, slope, 0.02).any()
    step = img.copy()
    step[3:] += 5.0                                   # between rows 2 and 3
    flags = refine_flags(step, resid, slope, 0.02)
    assert flags[2:4].all() and not flags[:2].any() and not flags[4:].any()
    resid[0, 0] = 1.0
    assert refine_flags(img, resid, slope, 0.02)[0, 0]


def test_light_core_mask():
    setup = load_scene(simple_scene(res=64, light="point", light_in_view=True))
    core = light_core_mask(setup, 4.0)
    assert 40 <= core.sum() <= 60                      # ~ pi * 4^2 pixels
    far = load_scene(simple_scene(res=64, light="point", light_in_view=False))
    assert light_core_mask(far, 4.0).sum() == 0


# --- agreement with volpath -----------------------------------------------------------------------

def _volpath(setup, spp, chunks):
    integ = volpath_integrator()
    ims = np.array([np.array(mi.render(setup.scene, integrator=integ, spp=spp // chunks, seed=k),
                             dtype=np.float64) for k in range(chunks)])
    return ims.mean(0), ims.var(0, ddof=1) / chunks


@pytest.mark.parametrize("light,in_view", [("spot", False), ("point", True)])
def test_agrees_with_volpath(light, in_view):
    """24x24, occluder: antialiased oracle vs volpath (2048 spp, 32 chunks), Z-test and bias."""
    setup = load_scene(simple_scene(res=24, light=light, light_in_view=in_view))
    mean, var = _volpath(setup, 2048, 32)
    img = render_oracle(setup, steps=256, subpixels=4, surface_subpixels=16, refine=4)
    core = light_core_mask(setup)
    assert (core.sum() > 0) == in_view
    r = compare(mean, var, img.full, core)
    assert r["ztest_pass_rate"] >= 0.98, r
    assert abs(r["bias_percent_outside_core"]) < max(1.0, 4 * r["bias_percent_outside_core_sigma"]), r
    # the same through the metrics dispatcher, mask = core + zero variance
    mask = np.broadcast_to(core[..., None], mean.shape) | (var == 0)
    rate = metrics.compute("ztest_pass_rate", mean, img.full, reference_variance=var, mask=mask)
    assert rate == pytest.approx(r["ztest_pass_rate"])


def test_shadow_epsilon_matters_for_volpath():
    """Mitsuba's shadow rays stop (1 - 8.9e-4) short of the light and so does their
    transmittance: with sigma_t d = 2 the physical oracle is ~0.2 % darker than volpath."""
    setup = _no_occluder(res=4, light="point", sigma_t=2.0, g=0.0, light_in_view=True)
    a = render_oracle(setup, steps=256).inscatter.astype(np.float64)
    b = render_oracle(setup, steps=256, shadow_epsilon=0.0).inscatter.astype(np.float64)
    ratio = float(a.sum() / b.sum())
    assert 1.0005 < ratio < 1.01


@pytest.mark.slow
def test_agrees_with_volpath_high_spp():
    """Tighter: 32x32, 4096 spp in 32 chunks; pass rate >= 0.99 (z = 3, t with 31 dof)."""
    setup = load_scene(simple_scene(res=32, light="spot", light_in_view=True))
    mean, var = _volpath(setup, 4096, 32)
    img = render_oracle(setup, steps=1024, subpixels=4, surface_subpixels=16, refine=4)
    r = compare(mean, var, img.full, light_core_mask(setup))
    assert r["ztest_pass_rate"] >= 0.99, r
    assert abs(r["bias_percent_outside_core"]) < 4 * r["bias_percent_outside_core_sigma"] + 0.2, r


def test_halo_cell_average_at_the_light_pixel():
    """dense, the pixel the light projects into (110, 141 at 256^2): point samples of the
    unbounded 1/beta halo depend on how close a sample falls to the light (measured: 35.5,
    40.8, 152, 39.8, 38.8 for 16, 64, 256, 1024, 4096 lattice points); with the cell average
    for the sample whose cell holds the light they are 39.1, 38.5, 38.8, 38.9, 39.0."""
    setup = load_scene(str(SCENE_DIR / "dense.xml"), res=256)
    pix = np.array([110 * 256 + 141])
    eps = mitsuba_shadow_epsilon()

    def pixel(n, cells):
        offs = lattice_offsets(fibonacci_nearest(n))
        return _average(setup, 512, eps, pix, offs, "inscatter", None, 1 << 20,
                               want_residual=False, halo_cells=cells)[0][0].mean()
    fine = pixel(4096, True)
    for n in (64, 256, 1024):
        assert abs(pixel(n, True) / fine - 1) < 0.02
    assert pixel(256, False) > 2 * fine          # a lattice point almost on the light
    with pytest.raises(ValueError, match="halo"):
        render_oracle(setup, halo="disk")


def test_ray_pointing_exactly_away_from_the_light():
    """beta = pi (light straight behind the camera, on the ray's axis): sin(beta + gamma) is
    taken from the clamped sin(beta), so the quadrature stays finite and equals the numpy
    quadrature in t (before, sin(pi + gamma) rounded to <= 0 and the pixel was inf)."""
    from conftest import camera_dict, point_light, scene_dict, setup_of
    from validation.oracle import _trace
    setup = setup_of(scene_dict(camera_dict((0, 0, 0), (0, 0, 1), width=3, height=3,
                                            sigma_t=0.2, far_clip=20.0),
                                point_light((0, 0, -2), 10.0)))
    ray = mi.Ray3f(mi.Point3f(0, 0, 0.01), mi.Vector3f(0, 0, 1), 20.0 - 0.01, 0.0, [])
    ins, _ = _trace(setup, ray, 4096, want_surface=False)
    got = np.array([np.asarray(c)[0] for c in ins])
    med, lt = setup.medium, setup.light
    ref = inscatter_brute_force((0, 0, 0.01), (0, 0, 1), 20.0 - 0.01, lt.position, lt.intensity,
                                med.sigma_t, med.sigma_s)
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, ref, rtol=1e-5)
