"""The single-scattering oracle: closed forms, brute force, Mitsuba conventions, volpath."""
import dataclasses
import types

import epi_scatter  # noqa: F401  (LLVM + variant first)
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from conftest import SCENE_DIR
from validation import metrics
from validation.agreement import compare, light_core_mask, pixel_beta, simple_scene
from validation.ground_truth import volpath_integrator
from validation.oracle import (OracleSceneError, _average, _trace, camera_rays, emitted,
                               fibonacci_nearest, hg_phase, inscatter_brute_force,
                               lattice_offsets, load_setup, mitsuba_shadow_epsilon,
                               refine_flags, render_oracle, scene_lights, subpixel_offsets)


def _rays_np(setup):
    n = setup.camera.width * setup.camera.height
    ray = camera_rays(setup, np.arange(n), np.full(n, 0.5), np.full(n, 0.5))
    o = np.array(ray.o, dtype=np.float64).reshape(3, -1).T
    d = np.array(ray.d, dtype=np.float64).reshape(3, -1).T
    return o, d / np.linalg.norm(d, axis=1, keepdims=True), np.array(ray.maxt, dtype=np.float64)


def _no_occluder(res=8, **kw):
    kw.setdefault("reflectance", None)
    return load_setup(simple_scene(res=res, **kw))


def _light(setup, i=0):
    """Numpy description of emitter ``i`` (point or untextured spot), read independently of
    the oracle from ``mi.traverse``: kind, position, intensity, axis, cutoff, beam, falloff."""
    em = setup.scene.emitters()[i]
    p = mi.traverse(em)
    I = np.array(p["intensity.value"], dtype=np.float64).ravel()
    I = np.repeat(I, 3) if I.size == 1 else I
    if em.class_name() == "PointLight":
        return types.SimpleNamespace(kind="point", intensity=I, axis=None, falloff=None,
                                     position=np.array(p["position"], np.float64).ravel())
    m = np.array(p["to_world"].matrix, dtype=np.float64).reshape(-1, 4, 4)[0]
    cutoff = np.radians(float(p["cutoff_angle"][0]))
    beam = np.radians(float(p["beam_width"][0]))
    axis = m[:3, 2] / np.linalg.norm(m[:3, 2])

    def falloff(cos):            # docs/design.md §3: linear in the angle from the axis
        th = np.arccos(np.clip(cos, -1.0, 1.0))
        return np.clip((cutoff - th) / (cutoff - beam), 0.0, 1.0)
    return types.SimpleNamespace(kind="spot", intensity=I, axis=axis, falloff=falloff,
                                 position=m[:3, 3].copy(), to_world=m, cutoff=cutoff)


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
    lt = _light(setup)
    to_l = lt.position - o
    D = np.linalg.norm(to_l, axis=1)
    cos_b = np.sum(d * to_l, 1) / D
    sin_b = np.linalg.norm(np.cross(d, to_l), axis=1) / D
    beta = np.arctan2(sin_b, cos_b)
    gmax = np.arctan2(tmax * sin_b, D - tmax * cos_b)
    assert np.allclose(gmax, np.pi - beta, atol=1e-5)      # far clip 1e7: the sky limit
    want = sig_s[None, :] * lt.intensity[None, :] * (np.pi - beta)[:, None] / (
        4 * np.pi * D * sin_b)[:, None]
    np.testing.assert_allclose(img.inscatter.reshape(-1, 3), want, rtol=1e-5)
    assert np.all(img.surface == 0)


@pytest.mark.parametrize("light,g", [("point", 0.0), ("point", 0.7), ("spot", 0.3)])
def test_inscatter_matches_brute_force_in_t(light, g):
    """No occluder, sigma_t > 0: gamma quadrature == fine numpy quadrature in t."""
    setup = _no_occluder(res=6, light=light, g=g, sigma_t=0.3, light_in_view=True)
    img = render_oracle(setup, steps=1024, shadow_epsilon=0.0)
    o, d, tmax = _rays_np(setup)
    lt = _light(setup)
    falloff = None if lt.kind == "point" else (lambda u: lt.falloff(u @ lt.axis))
    for i in (0, 7, 14, 21, 35):
        bf = inscatter_brute_force(o[i], d[i], tmax[i], lt.position, lt.intensity,
                                   setup.medium.sigma_t, setup.medium.sigma_s, g, falloff)
        np.testing.assert_allclose(img.inscatter.reshape(-1, 3)[i], bf, rtol=2e-5)


def test_convergence_with_steps():
    """Smooth integrand (no occluder): midpoint error falls ~ steps^-2."""
    setup = _no_occluder(res=4, light="point", g=0.5, sigma_t=0.5, light_in_view=True)
    o, d, tmax = _rays_np(setup)
    lt, med = _light(setup), setup.medium
    ref = np.array([inscatter_brute_force(o[i], d[i], tmax[i], lt.position, lt.intensity,
                                          med.sigma_t, med.sigma_s, med.g) for i in range(16)])
    err = []
    for steps in (8, 32, 128):
        img = render_oracle(setup, steps=steps, shadow_epsilon=0.0).inscatter.astype(np.float64)
        err.append(np.max(np.abs(img.reshape(-1, 3) / ref - 1)))
    assert err[1] < err[0] / 8 and err[2] < err[1] / 8, err


def test_steps_converge_with_occluder():
    setup = load_setup(simple_scene(res=8, light="spot"))
    a = render_oracle(setup, steps=256).inscatter
    b = render_oracle(setup, steps=4096).inscatter
    np.testing.assert_allclose(a, b, rtol=2e-2, atol=1e-3 * float(b.max()))


def test_surface_term_closed_form():
    """Albedo 0: pixel = exp(-sigma_t t) R/pi cos I/d^2 exp(-sigma_t d (1 - eps)) on the floor."""
    setup = load_setup(simple_scene(res=8, light="point", albedo=0.0, occluder=False))
    img = render_oracle(setup, steps=8)
    assert np.all(img.inscatter == 0)
    o, d, _ = _rays_np(setup)
    t = (-1.0 - o[:, 1]) / d[:, 1]                   # floor y = -1
    p = o + t[:, None] * d
    hit = (t > 0) & (np.abs(p[:, 0]) < 6) & (np.abs(p[:, 2]) < 6)
    to_l = _light(setup).position - p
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
    setup = load_setup(d)
    assert setup.medium is None
    img = render_oracle(setup, steps=8)
    assert np.all(img.inscatter == 0) and img.surface.max() > 0
    np.testing.assert_array_equal(img.full, img.surface)


def test_mitsuba_spot_value_is_the_linear_falloff():
    """The spot's value the oracle takes from Mitsuba (``emitted``) is ``I / d^2`` times the
    falloff linear in the angle from the axis (docs/design.md §3), 1 inside the beam, 0 outside."""
    setup = _no_occluder(res=6, light="spot", g=0.0, sigma_t=0.3, light_in_view=True)
    lt = _light(setup)
    (ol,) = scene_lights(setup.scene)
    th = np.linspace(0, np.pi / 2, 91)
    e1 = np.cross(lt.axis, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    dirs = np.cos(th)[:, None] * lt.axis + np.sin(th)[:, None] * e1
    pts = lt.position + 2.0 * dirs
    ds, spec = emitted(ol, mi.Point3f(pts.T.astype(np.float32)))
    val = np.array(spec, dtype=np.float64)[0] * np.array(ds.dist, dtype=np.float64) ** 2
    want = lt.intensity[0] * lt.falloff(np.cos(th))
    np.testing.assert_allclose(val, want, atol=3e-4 * lt.intensity[0])
    assert val[0] == pytest.approx(lt.intensity[0], rel=1e-6) and val[-1] == 0


def test_subpixels_and_refine_are_averages():
    setup = load_setup(simple_scene(res=6, light="spot"))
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
    setup = load_setup(simple_scene(res=64, light="point", light_in_view=True))
    core = light_core_mask(setup, 4.0)
    assert 40 <= core.sum() <= 60                      # ~ pi * 4^2 pixels
    far = load_setup(simple_scene(res=64, light="point", light_in_view=False))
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
    setup = load_setup(simple_scene(res=24, light=light, light_in_view=in_view))
    mean, var = _volpath(setup, 2048, 32)
    img = render_oracle(setup, steps=256, subpixels=4, surface_subpixels=16, refine=4)
    core = light_core_mask(setup)
    assert (core.sum() > 0) == in_view
    r = compare(mean, var, img.full, core)
    assert r["ztest_pass_rate"] >= 0.98, r
    bias, sigma = r["bias_percent_outside_core"], r["bias_percent_outside_core_sigma"]
    assert abs(bias) < max(1.0, 4 * sigma), r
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
    setup = load_setup(simple_scene(res=32, light="spot", light_in_view=True))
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
    setup = load_setup(str(SCENE_DIR / "dense.xml"), res=256)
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
    from conftest import camera_dict, point_light, scene_dict
    setup = load_setup(scene_dict(camera_dict((0, 0, 0), (0, 0, 1), width=3, height=3,
                                            sigma_t=0.2, far_clip=20.0),
                                point_light((0, 0, -2), 10.0)))
    ray = mi.Ray3f(mi.Point3f(0, 0, 0.01), mi.Vector3f(0, 0, 1), 20.0 - 0.01, 0.0, [])
    ins, _ = _trace(setup, ray, 4096, want_surface=False)
    got = np.array([np.asarray(c)[0] for c in ins])
    med, lt = setup.medium, _light(setup)
    ref = inscatter_brute_force((0, 0, 0.01), (0, 0, 1), 20.0 - 0.01, lt.position, lt.intensity,
                                med.sigma_t, med.sigma_s)
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, ref, rtol=1e-5)


# --- several lights, textured spots, projectors -----------------------------------------------

T4 = mi.ScalarTransform4f


def _fog_camera(width=4, height=4, sigma_t=0.3, albedo=0.8, g=0.3):
    from conftest import camera_dict
    return camera_dict((0, 1.5, -6), (0, 1.5, 0), width=width, height=height, sigma_t=sigma_t,
                       albedo=albedo, g=g)


def _asymmetric_bitmap(h=6, w=9):
    """An RGB bitmap with no symmetry (a flipped u or v changes it), values in [0.05, 1]."""
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([(x + 1) / w, (y + 1) / h, ((x * 7 + y * 3) % 5 + 1) / 5], -1)
    img[0, 0] = (1.0, 0.05, 0.05)
    return mi.Bitmap(np.ascontiguousarray(img, dtype=np.float32))


def _texture_eval(tex, u, v):
    """``tex.eval`` at the uv points (numpy) -> (n, 3) float64: Mitsuba's own texture lookup."""
    si = dr.zeros(mi.SurfaceInteraction3f, len(u))
    si.uv = mi.Point2f(mi.Float(np.asarray(u, np.float32)), mi.Float(np.asarray(v, np.float32)))
    return np.array(tex.eval(si), dtype=np.float64).T.reshape(len(u), 3)


def _spot_uv(local, cutoff):
    """docs/design.md §3: spot uv = 0.5 + 0.5 (x, y) / (z tan(cutoff)) in the light's local frame."""
    t = np.tan(cutoff)
    return 0.5 + 0.5 * local[:, 0] / (local[:, 2] * t), 0.5 + 0.5 * local[:, 1] / (local[:, 2] * t)


def _projector_uv(local, fov_x, aspect):
    """docs/design.md §3: projector u = 0.5 - 0.5 x / (z tan(fov/2)), v = 0.5 - 0.5 aspect y / (...)."""
    t = np.tan(np.radians(fov_x) / 2)
    return (0.5 - 0.5 * local[:, 0] / (local[:, 2] * t),
            0.5 - 0.5 * aspect * local[:, 1] / (local[:, 2] * t))


def _one_ray(setup, o, d, t_max, steps=8192, surface=False):
    d = np.asarray(d, np.float64) / np.linalg.norm(d)
    ray = mi.Ray3f(mi.Point3f(*map(float, o)), mi.Vector3f(*map(float, d)), float(t_max),
                   0.0, [])
    ins, srf = _trace(setup, ray, steps, want_surface=surface, want_inscatter=True)
    return (np.array([np.asarray(c)[0] for c in ins]),
            np.array([np.asarray(c)[0] for c in srf]))


SPOT_POS, SPOT_TARGET = (0.2, 3.0, 0.3), (0.0, 0.0, 0.6)
RAYS = [((-3.0, 1.5, 0.4), (1.0, 0.0, 0.1)), ((-2.5, 1.1, -0.8), (1.0, 0.1, 0.45)),
        ((2.5, 2.0, 1.5), (-1.0, -0.15, -0.5))]


@pytest.mark.parametrize("texture", ["bitmap", "checkerboard"])
def test_textured_spot_matches_brute_force(texture):
    """A spot with a texture (a bilinear bitmap with no symmetry, or Mitsuba's procedural
    checkerboard) on single rays through its cone: the oracle (Mitsuba's sample_direction
    inside the gamma quadrature) == a numpy quadrature in t whose texture value is the
    texture's own ``eval`` at the uv of docs/design.md §3 -- an independent check of the mapping."""
    tex = ({"type": "bitmap", "bitmap": _asymmetric_bitmap(), "raw": True} if texture == "bitmap"
           else {"type": "checkerboard",                    # 2 x 2 cells over the cone
                 "color0": {"type": "rgb", "value": [0.9, 0.6, 0.2]},
                 "color1": {"type": "rgb", "value": [0.1, 0.3, 0.8]}})
    spot = {"type": "spot", "cutoff_angle": 40.0, "beam_width": 30.0, "texture": tex,
            "to_world": T4().look_at(origin=list(SPOT_POS), target=list(SPOT_TARGET),
                                     up=[0, 0, 1]),
            "intensity": {"type": "rgb", "value": [30.0, 20.0, 10.0]}}
    setup = load_setup({"type": "scene", "camera": _fog_camera(), "gobo": spot})
    lt = _light(setup)
    tex_obj = mi.load_dict(tex)
    R = lt.to_world[:3, :3]
    med = setup.medium

    def weight(u, flip=False):              # unit directions light -> x, (n, 3)
        local = u @ R                        # R^T u: the light's local frame (+z the axis)
        uu, vv = _spot_uv(local, lt.cutoff)
        if flip:
            uu = 1.0 - uu
        T = _texture_eval(tex_obj, uu, vv)
        return (lt.falloff(local[:, 2]) * (local[:, 2] > 0))[:, None] * T

    for o, d in RAYS:
        got, _ = _one_ray(setup, o, d, 8.0)
        want = _brute_rgb(o, d, 8.0, lt, med, weight)
        np.testing.assert_allclose(got, want, rtol=2e-3 if texture == "checkerboard" else 2e-4)
        assert got.max() > 0
    # the test can fail: with a mirrored u the twin is far off on the first ray
    o, d = RAYS[0]
    wrong = _brute_rgb(o, d, 8.0, lt, med, lambda u: weight(u, flip=True))
    assert np.max(np.abs(wrong / _one_ray(setup, o, d, 8.0)[0] - 1)) > 0.1


def _brute_rgb(o, d, t_max, lt, med, weight):
    """``inscatter_brute_force`` with an RGB angular weight: one channel at a time."""
    out = np.zeros(3)
    for c in range(3):
        out[c] = inscatter_brute_force(o, d, t_max, lt.position, lt.intensity,
                                       med.sigma_t, med.sigma_s, med.g,
                                       lambda u: weight(u)[:, c])[c]
    return out


def test_projector_matches_brute_force():
    """A textured projector (bitmap of aspect 3:2, no symmetry) on single rays and on a floor:
    the oracle == a numpy twin with the value pi scale E(uv) / (z^2 cos) and the uv of
    docs/design.md §3 (zero outside the frame), E from the bitmap's own ``eval``."""
    bmp = _asymmetric_bitmap(6, 9)
    tex = {"type": "bitmap", "bitmap": bmp, "raw": True}
    fov, scale = 50.0, 4.0
    to_world = T4().look_at(origin=list(SPOT_POS), target=list(SPOT_TARGET), up=[0, 0, 1])
    proj = {"type": "projector", "fov": fov, "scale": scale, "irradiance": tex,
            "to_world": to_world}
    from conftest import floor_dict
    setup = load_setup({"type": "scene", "camera": _fog_camera(), "slide": proj,
                        "floor": floor_dict(half=6.0, y=0.0, r=0.5)})
    (ol,) = scene_lights(setup.scene)
    assert ol.kind == "projector"
    np.testing.assert_allclose(ol.position, SPOT_POS, atol=1e-6)
    tex_obj = mi.load_dict(tex)
    R = np.array(to_world.matrix, dtype=np.float64)[:3, :3]
    med = setup.medium
    lt = types.SimpleNamespace(position=np.array(SPOT_POS), intensity=np.ones(3))

    def weight(u):                           # pi scale E(uv) / cos^3 = (value) * d^2
        local = u @ R
        uu, vv = _projector_uv(local, fov, 9 / 6)
        inside = (uu >= 0) & (uu <= 1) & (vv >= 0) & (vv <= 1) & (local[:, 2] > 0)
        E = _texture_eval(tex_obj, np.clip(uu, 0, 1), np.clip(vv, 0, 1))
        return np.where(inside[:, None], np.pi * scale * E / local[:, 2:3] ** 3, 0.0)

    for o, d in RAYS:
        got, _ = _one_ray(setup, o, d, 6.0, steps=65536)     # clear of the floor; the frame
        # edge is a jump, where the midpoint rule converges in 1 / steps
        want = _brute_rgb(o, d, 6.0, lt, med, weight)
        np.testing.assert_allclose(got, want, rtol=2e-4)
        assert got.max() > 0
    # surface term on the floor: exp(-s (t + d)) R/pi cos * value (_trace: shadow_epsilon 0)
    o = np.array([-1.0, 2.5, -1.0])
    for target in ((0.3, 0.0, 0.9), (-0.4, 0.0, 0.2), (0.8, 0.0, 1.4)):
        d = np.array(target) - o
        t = np.linalg.norm(d)
        _, got = _one_ray(setup, o, d, 100.0, steps=8, surface=True)
        to_l = np.array(SPOT_POS) - np.array(target)
        dist = np.linalg.norm(to_l)
        u = -to_l / dist
        val = weight(u[None, :])[0] / dist ** 2
        tau = t + dist
        want = 0.5 / np.pi * (to_l[1] / dist) * val * np.exp(-med.sigma_t * tau)
        np.testing.assert_allclose(got, want, rtol=2e-5)
        assert got.max() > 0


def _two_light_scene(which=("point", "spot"), res=8):
    from conftest import floor_dict, sphere_dict
    d = {"type": "scene", "camera": _fog_camera(res, res),
         "floor": floor_dict(half=6.0, y=0.0), "ball": sphere_dict((0.3, 1.2, 0.5), 0.4)}
    if "point" in which:
        d["lamp"] = {"type": "point", "position": [-1.2, 2.6, 0.8],
                     "intensity": {"type": "rgb", "value": [20.0, 15.0, 10.0]}}
    if "spot" in which:
        d["gobo"] = {"type": "spot", "cutoff_angle": 35.0, "beam_width": 25.0,
                     "texture": {"type": "checkerboard",
                                 "to_uv": mi.ScalarTransform3f().scale([4.0, 4.0])},
                     "to_world": T4().look_at(origin=[1.5, 3.0, 0.5], target=[0.0, 0.0, 0.5],
                                              up=[0, 0, 1]),
                     "intensity": {"type": "rgb", "value": [40.0, 40.0, 40.0]}}
    if "projector" in which:
        d["slide"] = {"type": "projector", "fov": 45.0, "scale": 3.0,
                      "irradiance": {"type": "bitmap", "bitmap": _asymmetric_bitmap(6, 9),
                                     "raw": True, "filter_type": "nearest"},
                      "to_world": T4().look_at(origin=[-1.0, 3.2, -0.5], target=[0.3, 0.0, 0.8],
                                               up=[0, 0, 1])}
    return load_setup(d)


def test_two_lights_are_the_sum_of_each_alone():
    both = render_oracle(_two_light_scene(), steps=256, subpixels=2)
    a = render_oracle(_two_light_scene(("point",)), steps=256, subpixels=2)
    b = render_oracle(_two_light_scene(("spot",)), steps=256, subpixels=2)
    for term in ("inscatter", "surface", "full"):
        x, y = getattr(a, term).astype(np.float64), getattr(b, term).astype(np.float64)
        assert x.max() > 0 and y.max() > 0
        np.testing.assert_allclose(getattr(both, term), x + y, rtol=1e-5,
                                   atol=1e-7 * float((x + y).max()))
    assert [lt.kind for lt in scene_lights(_two_light_scene().scene)] == ["point", "spot"]


@pytest.mark.parametrize("emitter,cls", [
    ({"type": "constant"}, "ConstantBackgroundEmitter"),
    (None, "AreaLight"),
])
def test_unsupported_emitter_is_an_error(emitter, cls):
    d = simple_scene(res=4, light="point")
    if emitter is None:
        d["box"]["emitter"] = {"type": "area", "radiance": {"type": "rgb", "value": [1, 1, 1]}}
    else:
        d["sun"] = emitter
    with pytest.raises(OracleSceneError, match=cls) as exc:
        load_setup(d)
    assert isinstance(exc.value, ValueError)
    if emitter is not None:
        assert "'sun'" in str(exc.value)
    # the same from a scene loaded elsewhere: the oracle reads the emitters itself
    scene = mi.load_dict(d, optimize=False)
    with pytest.raises(ValueError, match=cls):
        scene_lights(scene)


def test_light_core_covers_every_light():
    """Two point lights in view: the core mask is the union of the two cores."""
    def setup_with(*positions):
        d = simple_scene(res=64, light="point", light_in_view=True)
        del d["light"]
        for k, p in enumerate(positions):
            d[f"lamp{k}"] = {"type": "point", "position": list(p),
                             "intensity": {"type": "rgb", "value": [5, 5, 5]}}
        return load_setup(d)
    p0, p1 = (-0.8, 1.6, 1.0), (0.9, 0.2, 1.0)
    m0 = light_core_mask(setup_with(p0))
    m1 = light_core_mask(setup_with(p1))
    both = light_core_mask(setup_with(p0, p1))
    assert 40 <= m0.sum() <= 60 and 40 <= m1.sum() <= 60 and not np.any(m0 & m1)
    np.testing.assert_array_equal(both, m0 | m1)
    assert np.all(np.isinf(pixel_beta(load_setup({"type": "scene", "camera": _fog_camera()}))))


@pytest.mark.parametrize("which", [pytest.param(("point", "spot"), marks=pytest.mark.slow),
                                   ("projector",)])                    # slow: 5 minutes
def test_textured_lights_agree_with_volpath(which):
    """24x24: a point light plus a checkerboard spot, and a projector with a nearest-filtered
    bitmap (hard texel edges): antialiased oracle vs volpath (2048 spp, 32 chunks)."""
    setup = _two_light_scene(which, res=24)
    mean, var = _volpath(setup, 2048, 32)
    img = render_oracle(setup, steps=256, subpixels=4, surface_subpixels=16, refine=4)
    core = light_core_mask(setup)
    r = compare(mean, var, img.full, core)
    assert r["elements_tested"] > 300, r
    assert r["ztest_pass_rate"] >= 0.98, r
    bias, sigma = r["bias_percent_outside_core"], r["bias_percent_outside_core_sigma"]
    assert abs(bias) < max(1.0, 4 * sigma), r


def test_texture_orientation_of_spot_and_projector():
    """Which texel lands where (docs/design.md §3 asks which image row v = 0 is): a bitmap's uv (0, 0)
    is its first row and column (the top-left pixel of the image file). With Mitsuba's look_at
    frame (local +x = left, +y = up, seen from behind the light looking along its axis), a
    projector throws the image upright (top-left texel to the upper left); a spot's uv runs the
    other way on both axes, so its texture lands rotated by 180 degrees (top-left texel to the
    lower right)."""
    img = np.full((4, 4, 3), 0.1, np.float32)
    img[0, 0] = (1.0, 0.0, 0.0)                      # top-left texel of the image: red
    tex = {"type": "bitmap", "bitmap": mi.Bitmap(img), "raw": True, "filter_type": "nearest"}
    np.testing.assert_allclose(_texture_eval(mi.load_dict(tex), [0.1], [0.1])[0], (1, 0, 0))
    frame = T4().look_at(origin=[0, 0, 0], target=[0, 0, 1], up=[0, 1, 0])
    left = np.array(frame.matrix)[:3, 0]             # local +x in world space
    assert np.allclose(left, (1, 0, 0)) or np.allclose(left, (-1, 0, 0))
    scene = mi.load_dict({"type": "scene",
                          "spot": {"type": "spot", "cutoff_angle": 45.0, "beam_width": 44.0,
                                   "texture": tex, "to_world": frame},
                          "proj": {"type": "projector", "fov": 90.0, "irradiance": tex,
                                   "to_world": frame}})
    spot, proj = scene_lights(scene)
    up_left = np.array([0.0, 0.0, 1.0]) + 0.7 * left + 0.7 * np.array([0, 1, 0])
    down_right = np.array([0.0, 0.0, 1.0]) - 0.7 * left - 0.7 * np.array([0, 1, 0])

    def colour(light, p):
        _, spec = emitted(light, mi.Point3f(*map(float, p)))
        c = np.array(spec, dtype=np.float64).ravel()
        return c / c.max()
    np.testing.assert_allclose(colour(proj, up_left), (1, 0, 0), atol=1e-6)
    np.testing.assert_allclose(colour(proj, down_right), (1, 1, 1), atol=1e-6)
    np.testing.assert_allclose(colour(spot, down_right), (1, 0, 0), atol=1e-6)
    np.testing.assert_allclose(colour(spot, up_left), (1, 1, 1), atol=1e-6)


# --- fog bounded by a null shape ---------------------------------------------------------------

BOX_LO, BOX_HI = np.array([-2.0, 0.2, -2.0]), np.array([2.0, 2.2, 2.0])


def _fog_box_scene(res=4, sigma_t=0.4, light=(0.3, 0.9, 0.2), camera=(0.5, 1.2, -7.0),
                   sensor_medium=False, shapes=True):
    """A fog box (null cube, interior medium) above a floor; camera outside by default."""
    from conftest import camera_dict, floor_dict, sphere_dict
    cam = camera_dict(camera, (0, 0.8, 0), width=res, height=res, medium=False)
    if sensor_medium:
        cam["medium"] = {"type": "ref", "id": "fog"}
    c, h = (BOX_LO + BOX_HI) / 2, (BOX_HI - BOX_LO) / 2
    d = {"type": "scene", "camera": cam,
         "fog": {"type": "homogeneous", "id": "fog", "sigma_t": sigma_t, "albedo": 0.8,
                 "phase": {"type": "hg", "g": 0.3}},
         "box": {"type": "cube", "to_world": T4().translate(c.tolist()).scale(h.tolist()),
                 "bsdf": {"type": "null"}, "interior": {"type": "ref", "id": "fog"}},
         "lamp": {"type": "point", "position": list(light),
                  "intensity": {"type": "rgb", "value": [10.0, 10.0, 10.0]}}}
    if shapes:
        d["floor"] = floor_dict(half=5, y=0.0)
        d["ball"] = sphere_dict((0.6, 0.9, 0.5), 0.25)
    return d


def _slab(o, d, lo, hi):
    """Entry and exit distances of the rays o + t d (d (n, 3)) through the box [lo, hi]."""
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = (lo - o) / d, (hi - o) / d
    t0 = np.max(np.minimum(a, b), axis=-1)
    t1 = np.min(np.maximum(a, b), axis=-1)
    return np.maximum(t0, 0.0), np.maximum(t1, np.maximum(t0, 0.0))


def test_fog_bounds_holds_only_the_last_scene():
    """A scene that ``fog_bounds`` has seen is let go when the next one comes: every live
    shape is traced in each symbolic call of every later kernel (see ``_FOG_BOUNDS``)."""
    import sys
    from validation.oracle import fog_bounds
    a = load_setup(_fog_box_scene(light=(0.3, 0.9, 0.2), shapes=False)).scene
    b = load_setup(_fog_box_scene(light=(3.2, 1.5, 0.4), shapes=False)).scene
    alone = sys.getrefcount(a)
    assert fog_bounds(a).shape_id == "box" and sys.getrefcount(a) > alone
    assert fog_bounds(a) is not None and sys.getrefcount(a) == alone + 1    # built once
    assert fog_bounds(b).shape_id == "box" and sys.getrefcount(a) == alone


@pytest.mark.parametrize("light", [(0.3, 0.9, 0.2), (3.2, 1.5, 0.4)])
def test_bounded_fog_matches_brute_force(light):
    """Camera outside a fog box, a light inside it or outside it; single rays without
    occluders: the oracle == a numpy quadrature in t over the inside part of the ray only,
    ``sigma_s I rho / d^2 exp(-sigma_t ((t - t_in) + inside part of x -> L))``."""
    setup = load_setup(_fog_box_scene(light=light, shapes=False))
    med = setup.medium
    assert med is None                                   # the sensor sees vacuum
    from validation.oracle import fog_bounds
    fb = fog_bounds(setup.scene)
    assert fb.shape_id == "box" and not fb.camera_inside
    sig_t, sig_s, g = 0.4, 0.4 * 0.8, 0.3
    L = np.array(light)
    rays = [((-5.0, 0.6, 0.1), (1.0, 0.05, 0.02)), ((0.5, 1.2, -7.0), (0.02, -0.03, 1.0)),
            ((1.0, 3.5, -4.0), (-0.1, -0.35, 1.0))]
    for o, d in rays:
        o, d = np.array(o), np.array(d) / np.linalg.norm(d)
        got, _ = _one_ray(setup, o, d, 50.0, steps=8192)
        t_in, t_out = _slab(o, d, BOX_LO, BOX_HI)
        assert t_out > t_in + 1.0
        xg, wg = np.polynomial.legendre.leggauss(64)
        edges = np.linspace(t_in, t_out, 2001)
        half, mid = 0.5 * (edges[1:] - edges[:-1])[:, None], 0.5 * (edges[1:] + edges[:-1])[:, None]
        t, w = (half * xg + mid).ravel(), (half * wg).ravel()
        x = o + t[:, None] * d
        v = L - x
        dist = np.linalg.norm(v, axis=1)
        a, b = _slab(x, v / dist[:, None], BOX_LO, BOX_HI)
        inside_l = np.minimum(b, dist) - np.minimum(a, dist)
        f = hg_phase((v @ d) / dist, g) / dist ** 2 * np.exp(-sig_t * ((t - t_in) + inside_l))
        want = sig_s * 10.0 * np.sum(w * f)
        np.testing.assert_allclose(got, want, rtol=1e-4)
        assert want > 0


def test_bounded_fog_that_holds_everything_is_the_unbounded_fog():
    """Camera, light and shapes inside the fog box (the sensor references its medium) and
    every camera ray ends on the floor inside it: the same images as the fog filling all space
    (sensor medium, no box)."""
    d = _fog_box_scene(res=8, camera=(0.5, 1.8, -1.0), sensor_medium=True)
    d["camera"]["fov"] = 20.0
    d["camera"]["to_world"] = T4().look_at(origin=[0.5, 1.8, -1.0], target=[0.2, 0.3, 0.4],
                                           up=[0, 1, 0])
    d["ball"]["center"] = [0.3, 1.0, 0.8]
    d["floor"]["to_world"] = T4().translate([0.0, 0.3, 0.0]).rotate([1, 0, 0], -90).scale(1.9)
    bounded = render_oracle(load_setup(d), steps=256)
    assert np.all(bounded.surface > 0)                  # every ray ends on the floor or ball
    free = dict(d)
    del free["box"]
    free["camera"] = dict(d["camera"], medium={"type": "ref", "id": "fog"})
    unbounded = render_oracle(load_setup(free), steps=256)
    for term in ("inscatter", "surface"):
        ref = getattr(unbounded, term)
        assert ref.max() > 0
        np.testing.assert_allclose(getattr(bounded, term), ref, rtol=2e-5,
                                   atol=1e-6 * float(ref.max()))


def test_bounded_fog_errors():
    d = _fog_box_scene()
    d["box2"] = dict(d["box"], to_world=T4().translate([6.0, 1.0, 0.0]))
    with pytest.raises(OracleSceneError, match="2 fog boundaries"):
        load_setup(d)
    d = _fog_box_scene()
    d["ball"]["interior"] = {"type": "ref", "id": "fog"}
    with pytest.raises(OracleSceneError, match="'ball' has a medium"):
        load_setup(d)
    with pytest.raises(OracleSceneError, match="inside the fog boundary 'box'"):
        load_setup(_fog_box_scene(camera=(0.5, 1.2, -1.5)))        # inside, no sensor medium
    with pytest.raises(OracleSceneError, match="outside the fog boundary 'box'"):
        load_setup(_fog_box_scene(sensor_medium=True))              # outside, sensor medium


def test_bounded_fog_agrees_with_volpath():
    """24x24, camera outside the fog box, light inside, a sphere and a floor (outside the
    box, lit through its walls): antialiased oracle vs volpath (2048 spp, 32 chunks)."""
    setup = load_setup(_fog_box_scene(res=24))
    mean, var = _volpath(setup, 2048, 32)
    img = render_oracle(setup, steps=256, subpixels=4, surface_subpixels=16, refine=4)
    assert img.inscatter.max() > 0
    r = compare(mean, var, img.full, light_core_mask(setup))
    assert r["elements_tested"] > 1000, r
    assert r["ztest_pass_rate"] >= 0.98, r
    bias, sigma = r["bias_percent_outside_core"], r["bias_percent_outside_core_sigma"]
    assert abs(bias) < max(1.0, 4 * sigma), r


def test_cli_compare_to(tmp_path, capsys):
    from validation.oracle import image_difference, main
    scene = str(SCENE_DIR / "shafts_point.xml")
    assert main([scene, "--out", str(tmp_path / "a"), "--res", "8", "--steps", "64",
                 "--quiet"]) == 0
    assert main([scene, "--out", str(tmp_path / "b"), "--res", "8", "--steps", "64",
                 "--quiet", "--compare-to", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    assert "shafts_point full vs" in out and "max_rel 0," in out
    d = image_difference(np.array([1.0, 2.0, 0.0]), np.array([1.1, 2.0, 0.5]))
    assert d["max_rel"] == pytest.approx(0.1) and d["zero_mismatch"] == 1
    assert d["max_abs_over_p99"] == pytest.approx(0.5 / np.percentile([1.0, 2.0, 0.0], 99))


def _occluder_in_fog_scene(res=24, camera_inside=False, light="spot"):
    """A fog cube (null, sigma_t 0.35) holding a floor and a small diffuse cube; the light
    (a spot or a point at (-5, 4, -1)) outside it; the camera inside or outside."""
    from conftest import diffuse
    origin = [0.5, 1.6, 0.5] if camera_inside else [0.5, 2.0, 6.0]
    cam = {"type": "perspective", "fov": 60.0,
           "to_world": T4().look_at(origin=origin, target=[-0.5, 0.8, -1.5], up=[0, 1, 0]),
           "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
           "sampler": {"type": "independent"}}
    if camera_inside:
        cam["medium"] = {"type": "ref", "id": "fog"}
    lamp = ({"type": "spot", "cutoff_angle": 30.0, "beam_width": 20.0,
             "to_world": T4().look_at(origin=[-5, 4, -1], target=[0, 0.5, -1.5], up=[0, 1, 0])}
            if light == "spot" else {"type": "point", "position": [-5.0, 4.0, -1.0]})
    lamp["intensity"] = {"type": "rgb", "value": [200.0] * 3}
    return {"type": "scene", "camera": cam, "lamp": lamp,
            "fog": {"type": "homogeneous", "id": "fog", "sigma_t": 0.35, "albedo": 0.8,
                    "phase": {"type": "isotropic"}},
            "box": {"type": "cube", "to_world": T4().translate([0, 1.5, -1]).scale([3, 2.5, 3]),
                    "bsdf": {"type": "null"}, "interior": {"type": "ref", "id": "fog"}},
            "floor": {"type": "rectangle", "bsdf": diffuse(0.5),
                      "to_world": T4().rotate([1, 0, 0], -90).scale(2.5)},
            "small": {"type": "cube", "bsdf": diffuse(0.6),
                      "to_world": T4().translate([-1, 0, -1.5]).scale([0.3, 1, 0.3])}}


def test_the_renderers_setup_of_a_bounded_fog_is_refused():
    """The renderer's setup of a bounded fog traces a copy of the scene without the null
    boundary (and carries the fog as its medium): integrated as it is, the oracle filled all
    space with fog, and with the light outside the bound its in-scatter came out 2.3x (camera
    inside) and 4.9x (outside) too dark (sums 124 against 286 and 17.3 against 85.7 for
    load_setup's and volpath's, 32x32, before the fix). It is refused now; a setup of a fog
    filling the scene is read again from its Mitsuba scene (the same images), and
    ``file_setup`` loads the scene file of a renderer's setup (the same images as load_setup)."""
    from epi_scatter import load_scene
    from validation.oracle import file_setup
    for inside in (False, True):
        with pytest.raises(OracleSceneError, match="bounded by a shape"):
            render_oracle(load_scene(_occluder_in_fog_scene(4, inside)), steps=8)
    d = simple_scene(res=6)
    np.testing.assert_array_equal(render_oracle(load_scene(d), steps=32).full,
                                  render_oracle(load_setup(d), steps=32).full)
    path = str(SCENE_DIR / "fog_box_window.xml")
    again = render_oracle(file_setup(load_scene(path, res=8)), steps=32)
    np.testing.assert_array_equal(again.full, render_oracle(load_setup(path, res=8), steps=32).full)
    assert again.inscatter.max() > 0
    with pytest.raises(OracleSceneError, match="not a scene file"):
        file_setup(load_scene(d))


@pytest.mark.parametrize("camera_inside,light", [
    pytest.param(False, "spot", marks=pytest.mark.slow), (True, "point")])
def test_occluder_inside_the_fog_agrees_with_volpath(camera_inside, light):
    """The fog cube holding a floor and a small cube, the light outside it (the scene of the
    refused renderer setup above): antialiased oracle vs volpath (2048 spp, 32 chunks)."""
    setup = load_setup(_occluder_in_fog_scene(24, camera_inside, light))
    mean, var = _volpath(setup, 2048, 32)
    img = render_oracle(setup, steps=256, subpixels=4, surface_subpixels=16, refine=4)
    assert img.inscatter.max() > 0 and img.surface.max() > 0
    r = compare(mean, var, img.full, light_core_mask(setup))
    assert r["elements_tested"] > mean.size / 2, r        # the rest: black in both
    assert r["ztest_pass_rate"] >= 0.98, r
    bias, sigma = r["bias_percent_outside_core"], r["bias_percent_outside_core_sigma"]
    assert abs(bias) < max(1.0, 4 * sigma), r


# --- the sun: a directional light in bounded fog --------------------------------------------------

SUN = np.array([0.6, -1.0, 0.35]) / np.linalg.norm([0.6, -1.0, 0.35])   # the way it travels
BALL_C, BALL_R = np.array([0.3, 1.3, 0.2]), 0.35


def _sun(direction=SUN, irradiance=(3.0, 2.5, 2.0)):
    return {"type": "directional", "direction": [float(v) for v in direction],
            "irradiance": {"type": "rgb", "value": list(irradiance)}}


def _sun_box_scene(res=4, sigma_t=0.4, camera=(0.5, 1.2, -7.0), sensor_medium=False):
    """The fog box of ``_fog_box_scene`` (grey or RGB ``sigma_t``) lit by the sun alone, a
    ball inside it (casting a shadow), the floor below it (outside the fog)."""
    from conftest import sphere_dict
    d = _fog_box_scene(res=res, camera=camera, sensor_medium=sensor_medium)
    del d["lamp"]
    sig = np.broadcast_to(np.asarray(sigma_t, float), 3)
    d["fog"]["sigma_t"] = {"type": "rgb", "value": (sig / sig.max()).tolist()}
    d["fog"]["scale"] = float(sig.max())
    d["ball"] = sphere_dict(BALL_C.tolist(), BALL_R)
    d["sun"] = _sun()
    return d


def _ball_hit(x, a):
    """Distance along the rays from the points ``x`` (n, 3) towards the unit ``a`` to the
    ball's surface (inf where they miss it; the points are outside it)."""
    v = BALL_C - x
    b = v @ a
    disc = BALL_R ** 2 - (np.sum(v * v, 1) - b * b)
    t = b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _ball_shadow(x, a):
    """True where the ray from the points ``x`` (n, 3) towards the unit ``a`` meets the ball."""
    return np.isfinite(_ball_hit(x, a))


def test_sun_direction_and_value_are_mitsubas():
    """``direction`` and ``to_world`` (+z) give the way the light travels; Mitsuba's
    ``sample_direction`` puts the sun at ``2 max(R, |x - c|)`` (R, c: the scene's bounding
    sphere, R widened by RayEpsilon) with the irradiance as its value, as the oracle
    assumes."""
    from validation.oracle import sun_direction
    e = mi.load_dict(_sun())
    np.testing.assert_allclose(sun_direction(e), SUN, atol=1e-6)
    look = T4().look_at(origin=[0, 0, 0], target=[0.0, -1.0, 1.0], up=[0, 1, 0])
    e2 = mi.load_dict({"type": "directional", "to_world": look, "irradiance": 2.0})
    np.testing.assert_allclose(sun_direction(e2), np.array([0, -1, 1]) / np.sqrt(2), atol=1e-6)
    setup = load_setup(_sun_box_scene())
    sun = scene_lights(setup.scene)[0]
    assert sun.kind == "directional" and sun.position is None
    bb = setup.scene.bbox()
    c = (np.array(bb.min) + np.array(bb.max)) / 2
    R = np.linalg.norm(np.array(bb.max) - c) * (1 + float(mi.math.RayEpsilon))
    x = np.array([[0.0, 1.0, 0.0], c + [3 * R, 0.0, 0.0]])
    ds, spec = emitted(sun, mi.Point3f(x.T.astype(np.float32)))
    np.testing.assert_allclose(np.array(ds.dist), 2 * np.maximum(R, np.linalg.norm(x - c, axis=1)),
                               rtol=1e-5)
    np.testing.assert_allclose(np.array(ds.d).T[0], -SUN, atol=1e-6)   # one for all points
    np.testing.assert_allclose(np.array(spec).T[0], [3.0, 2.5, 2.0], rtol=1e-6)


@pytest.mark.parametrize("sigma_t", [0.4, (0.5, 0.3, 0.15)])
def test_sun_inscatter_matches_brute_force(sigma_t):
    """Camera rays from outside and inside the fog box, the ball's shadow across them, some
    ending on the ball: the oracle (8192 midpoints) == a numpy midpoint sum of 2^20 points
    over the inside part up to the ball,
    ``sigma_s E rho(w . a) V exp(-sigma_t ((t - t_in) + l(x)))``, with the ball's shadow and
    the sun ray's inside length ``l`` computed analytically (slab test, ray-sphere test)."""
    setup = load_setup(_sun_box_scene(sigma_t=sigma_t))
    sig_t = np.broadcast_to(np.asarray(sigma_t, float), 3)
    sig_s, g, E = 0.8 * sig_t, 0.3, np.array([3.0, 2.5, 2.0])
    a = -SUN
    rays = [((-5.0, 1.3, 0.1), (1.0, 0.02, 0.03)), ((0.5, 1.2, -7.0), (-0.1, 0.01, 1.0)),
            ((1.5, 1.9, -1.5), (-0.4, -0.25, 1.0)), ((-1.0, 0.6, 1.5), (0.6, 0.3, -0.8))]
    shadowed = ends = 0
    for o, d in rays:
        o, d = np.array(o), np.array(d) / np.linalg.norm(d)
        got, _ = _one_ray(setup, o, d, 50.0, steps=8192)
        t_in, t_out = _slab(o, d, BOX_LO, BOX_HI)
        t_out = min(t_out, float(_ball_hit(o[None], d)[0]))
        ends += t_out < 50.0 and _ball_shadow(o[None], d)[0]
        n = 1 << 20
        t = t_in + (np.arange(n) + 0.5) * (t_out - t_in) / n
        x = o + t[:, None] * d
        _, l_sun = _slab(x, np.tile(a, (n, 1)), BOX_LO, BOX_HI)   # x inside: t_in = 0
        vis = ~_ball_shadow(x, a)
        shadowed += int(np.count_nonzero(~vis))
        f = vis[:, None] * np.exp(-np.outer((t - t_in) + l_sun, sig_t))
        want = sig_s * E * hg_phase(float(d @ a), g) * f.sum(0) * (t_out - t_in) / n
        assert np.all(want > 0)
        np.testing.assert_allclose(got, want, rtol=2e-4)
    assert shadowed > 0 and 0 < ends < len(rays)


def test_sun_surface_term_closed_form():
    """Camera rays onto the floor (outside the box, lit through it, partly in the ball's
    shadow): ``E (r / pi) (n . a) exp(-sigma_t (l_cam + l_sun)) V`` with the inside lengths
    of both segments from the slab test and V from the ray-sphere test."""
    setup = load_setup(_sun_box_scene(sigma_t=0.4))
    E, a = np.array([3.0, 2.5, 2.0]), -SUN
    rng = np.random.default_rng(3)
    o = np.array([0.5, 3.0, -4.0])
    foot = BALL_C + SUN * BALL_C[1] / -SUN[1]             # the centre of the ball's shadow
    targets = [foot, foot + [0.2, 0.0, -0.1]] + [
        np.array([rng.uniform(-2.5, 2.5), 0.0, rng.uniform(-2.5, 2.5)]) for _ in range(10)]
    lit = dark = 0
    for target in targets:
        d = (target - o) / np.linalg.norm(target - o)
        _, got = _one_ray(setup, o, d, 50.0, steps=8, surface=True)
        t_hit = float(np.linalg.norm(target - o))
        c0, c1 = _slab(o[None], d[None], BOX_LO, BOX_HI)
        l_cam = float(np.clip(c1[0], 0, t_hit) - np.clip(c0[0], 0, t_hit))
        s0, s1 = _slab(target[None], a[None], BOX_LO, BOX_HI)
        l_sun = float(s1[0] - s0[0])
        vis = not _ball_shadow(target[None], a)[0]
        want = vis * E * 0.6 / np.pi * a[1] * np.exp(-0.4 * (l_cam + l_sun))
        # rtol: the oracle finds the exit of a ray that enters the box by a second ray spawned
        # at the entry, offset by (1 + max|p|) RayEpsilon ~ 3e-4 along its normal (measured
        # here: exp(-sigma_t ...) 6e-5 low)
        np.testing.assert_allclose(got, want, rtol=2e-4, atol=1e-9)
        lit += bool(vis and l_sun > 0)
        dark += not vis
    assert lit and dark


def test_sun_in_a_fog_that_fills_the_scene_is_refused():
    """The sensor's medium and no bound: volpath would attenuate the sun over a length that
    depends on the scene's size (``2 max(R, |x - c|)``); refused. Without any fog the sun
    lights the surfaces (E f_r cos V)."""
    d = simple_scene(res=4, light="point")
    d["sun"] = _sun()
    with pytest.raises(OracleSceneError, match="'sun' is a DirectionalEmitter in a fog that "
                                               "fills the scene"):
        load_setup(d)
    del d["fog"], d["sensor"]["medium"]
    img = render_oracle(load_setup(d), steps=8)
    assert img.surface.max() > 0 and img.inscatter.max() == 0


def test_suns_and_lamps_are_summed():
    """Two suns, a spot and a point light: the images are the sums of each light alone."""
    def scene(*keep):
        d = _occluder_in_fog_scene(res=6, camera_inside=True, light="spot")
        d["point"] = {"type": "point", "position": [0.5, 3.0, -1.0],
                      "intensity": {"type": "rgb", "value": [4.0, 4.0, 4.0]}}
        d["sun1"], d["sun2"] = _sun(), _sun((-0.3, -1.0, -0.5), (1.0, 1.5, 2.0))
        for k in ("lamp", "point", "sun1", "sun2"):
            if k not in keep:
                del d[k]
        return render_oracle(load_setup(d), steps=128)
    every = scene("lamp", "point", "sun1", "sun2")
    parts = [scene(k) for k in ("lamp", "point", "sun1", "sun2")]
    for term in ("inscatter", "surface"):
        total = sum(getattr(p, term).astype(np.float64) for p in parts)
        assert min(getattr(p, term).max() for p in parts) > 0
        np.testing.assert_allclose(getattr(every, term), total, rtol=1e-5,
                                   atol=1e-7 * total.max())


@pytest.mark.slow    # the suite's 5 minutes; the sun scenes' agreement: reports/oracle_agreement
@pytest.mark.parametrize("camera_inside,lamp", [(False, False), (True, True)])
def test_sun_agrees_with_volpath(camera_inside, lamp):
    """The fog cube holding a floor and a small cube, lit by the sun (camera outside) or by
    the sun and a point light outside the fog (camera inside): antialiased oracle vs volpath
    (2048 spp, 32 chunks), Z-test and bias as validation.agreement does."""
    d = _occluder_in_fog_scene(24, camera_inside, "point")
    if not lamp:
        del d["lamp"]
    d["sun"] = _sun((0.8, -1.0, 0.3))
    setup = load_setup(d)
    mean, var = _volpath(setup, 2048, 32)
    img = render_oracle(setup, steps=256, subpixels=4, surface_subpixels=16, refine=4)
    assert img.inscatter.max() > 0 and img.surface.max() > 0
    r = compare(mean, var, img.full, light_core_mask(setup))
    assert r["elements_tested"] > mean.size / 2, r
    assert r["ztest_pass_rate"] >= 0.98, r
    bias, sigma = r["bias_percent_outside_core"], r["bias_percent_outside_core_sigma"]
    assert abs(bias) < max(1.0, 4 * sigma), r
