"""epi_scatter.pipeline: render() end to end -- the in-scatter of unoccluded fog against a numpy
quadrature along the view ray, every scene's result record, Settings validation, slice
interpolation, sub-pixels, resampled shadow maps, and the accuracy against the oracle."""
import dataclasses
import math

import epi_scatter  # noqa: F401  (selects LLVM before drjit/mitsuba)
import mitsuba as mi
import numpy as np
import pytest

from conftest import (SCENE_DIR, SCENE_STEMS, camera_dict, floor_dict, point_light, scene_dict,
                      setup_of, sphere_dict, spot_light)
from epi_scatter import FrameCache, Settings, render
from epi_scatter.scene import load_scene

XG, WG = np.polynomial.legendre.leggauss(16)


def quad_along_ray(C, L, w, t0, t1, sigma_t, sigma_s, I, g=0.0, base=None):
    """Brute force (numpy, one ray, RGB): Int_t0^t1 sigma_s I rho exp(-sigma_t (t - base + d_l))
    / d_l^2 dt, x = C + t w, d_l = |L - x|; panels graded geometrically around the closest
    approach to the light. ``base``: where the camera-side attenuation starts (default t0, the
    ray origin, as volpath)."""
    base = t0 if base is None else base
    sigma_t = np.broadcast_to(sigma_t, 3)
    tc = float(np.clip(np.dot(L - C, w), t0, t1))
    b = max(float(np.linalg.norm(L - (C + tc * w))), 1e-9)
    off = b * np.geomspace(1e-3, 1e6, 80)
    pts = np.unique(np.clip(np.concatenate([[t0, t1, tc], tc + off, tc - off]), t0, t1))
    lo, hi = pts[:-1], pts[1:]
    t = (0.5 * (hi - lo)[:, None] * XG + 0.5 * (hi + lo)[:, None]).ravel()
    wt = (0.5 * (hi - lo)[:, None] * WG).ravel()
    x = C + t[:, None] * w
    v = L - x
    dl = np.linalg.norm(v, axis=1)
    cos_th = (v @ w) / dl
    rho = (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * cos_th) ** 1.5)
    f = wt * rho / dl ** 2
    return np.asarray(sigma_s) * I * np.array([f @ np.exp(-s * (t - base + dl)) for s in sigma_t])


def fog_setup(sigma_t=0.15, g=None, near_clip=None, res=16, chromatic=None):
    cam = camera_dict((0.0, 0.0, 6.0), (0.0, 0.0, 0.0), fov=50, width=res, height=res,
                      near_clip=near_clip, sigma_t=sigma_t, albedo=0.8, g=g)
    if chromatic is not None:
        cam["medium"]["sigma_t"] = {"type": "rgb", "value": list(chromatic)}
    return setup_of(scene_dict(cam, point_light((0.8, 1.2, 0.0), 20.0)))


def quadrature_image(setup, res, base_at_camera=False):
    from conftest import camera_directions, camera_local_directions, film_grid
    cam, med, light = setup.camera, setup.medium, setup.light
    u, v = film_grid(res, res)
    d = camera_directions(cam, u, v)
    dz = camera_local_directions(cam, u, v)[:, 2]
    near = float(setup.scene.sensors()[0].near_clip())
    far = float(setup.scene.sensors()[0].far_clip())
    out = np.array([quad_along_ray(cam.origin, light.position, d[i], near / dz[i], far / dz[i],
                                   med.sigma_t, med.sigma_s, light.intensity[0], med.g,
                                   0.0 if base_at_camera else None) for i in range(len(d))])
    return out.reshape(res, res, 3)


@pytest.mark.parametrize("kind", ["isotropic", "hg", "chromatic"])
def test_unoccluded_fog_vs_quadrature(kind):
    """No occluder, sigma_t > 0: render() against the quadrature in t from the near clip to the
    far clip (near clip 1e-4 here, so that where the camera-side attenuation starts does not
    matter, see the next tests). Measured relative error, max / median: isotropic
    1.0e-3 / 7e-5, HG g = 0.5 6.4e-4 / 2e-4, chromatic 1.1e-3 / 9e-5; the max is the pixel
    nearest the light (beta = 0.012), the rank-4 tables' error (rank 16: 1.7e-4)."""
    res = 16
    setup = fog_setup(near_clip=1e-4, res=res, **{"isotropic": {}, "hg": {"g": 0.5},
                                                   "chromatic": {"chromatic": (0.5, 0.25, 0.1)}}[kind])
    r = render(setup, Settings(slices=64, gamma_samples=256))
    ref = quadrature_image(setup, res)
    rel = np.abs(r.inscatter / ref - 1)
    assert rel.max() <= 1.5e-3 and np.median(rel) <= 3e-4, (rel.max(), np.median(rel))
    assert np.allclose(r.surface, 0) and np.array_equal(r.image, r.inscatter)


def test_open_fog_default_near_clip_vs_quadrature(small_setup):
    """open_fog as shipped (near clip 0.01): measured max relative error 1.0e-3 (the pixel
    nearest the light; 1.9e-3 before the near-clip fix 42d0f12)."""
    setup = small_setup("open_fog", 16)
    r = render(setup, Settings(slices=64, gamma_samples=256))
    rel = np.abs(r.inscatter / quadrature_image(setup, 16) - 1)
    assert rel.max() <= 1.5e-3, rel.max()


def test_camera_side_attenuation_starts_at_near_clip():
    """Near clip 0.5: the camera-side attenuation starts at the ray origin, as in volpath
    (before 42d0f12 it started at the camera: 8 % too dark here). Measured 1.4e-4."""
    res = 8
    setup = fog_setup(near_clip=0.5, res=res)
    r = render(setup, Settings(slices=64, gamma_samples=256))
    rel = np.abs(r.inscatter / quadrature_image(setup, res) - 1)
    assert rel.max() <= 5e-4, rel.max()


def _light_near_camera(offset, res=8):
    cam = camera_dict((0.0, 0.0, 6.0), (0.0, 0.0, 0.0), fov=50, width=res, height=res,
                      sigma_t=0.15, albedo=0.8)
    return setup_of(scene_dict(cam, point_light((offset, 0.0, 6.0 - offset), 20.0)))


@pytest.mark.parametrize("offset,tol", [(1e-3, 0.025), (0.05, 1e-4)])
def test_light_close_to_the_camera(offset, tol):
    """D -> 0 (docs/design.md §2 singular places): measured ratio to the quadrature 0.984 .. 0.997 at
    D = 1.4e-3 (the segment starts at u ~ 0.99, the tables' last cells), 1 +- 7e-6 at D = 0.07."""
    setup = _light_near_camera(offset)
    r = render(setup, Settings(slices=64, gamma_samples=256))
    rel = np.abs(r.inscatter / quadrature_image(setup, 8) - 1)
    assert rel.max() <= tol, rel.max()


@pytest.mark.parametrize("offset", [0.0, 1e-5])
def test_camera_at_the_light(offset):
    setup = _light_near_camera(offset)
    r = render(setup, Settings(slices=64, gamma_samples=256))
    rel = np.abs(r.inscatter / quadrature_image(setup, 8) - 1)
    assert rel.max() <= 0.02, rel.max()


# ------------------------------------------------------------------------------------------
# Every scene
# ------------------------------------------------------------------------------------------
PER_RAY = ("depth", "surface", "beta", "alpha", "gamma_min", "gamma_max", "slice", "intervals",
           "iterations", "unfinished")
STAGES = ("rectified", "minmax_min", "minmax_max", "alphas", "lowrank_A", "lowrank_G",
          "singular_values") + PER_RAY
TIMINGS = ("depth", "epipolar", "rectify", "minmax", "lowrank", "radiance", "total")


@pytest.mark.parametrize("stem", SCENE_STEMS)
def test_render_every_scene(small_setup, stem):
    """Every bundled scene: finite non-negative images, image = surface + in-scatter (the sum
    of the lights' parts), and each light's stages (per colour channel for a coloured
    texture: ``"<r|g|b>/<name>"``), their shapes and timings."""
    setup = small_setup(stem, 24)
    r = render(setup, Settings(gamma_samples=256))
    for img in (r.image, r.inscatter, r.surface):
        assert img.shape == (24, 24, 3) and img.dtype == np.float32
        assert np.all(np.isfinite(img)) and np.all(img >= 0)
    np.testing.assert_allclose(r.image, r.surface + r.inscatter, rtol=1e-6)
    assert r.inscatter.max() > 0
    assert list(r.lights) == [lt.id for lt in setup.lights]
    np.testing.assert_allclose(r.inscatter, sum(lr.inscatter for lr in r.lights.values()),
                               rtol=1e-5, atol=1e-7)
    assert r.stages["depth"].shape == r.stages["surface"].shape[:2] == (24, 24)
    # open_fog has no shape: no occluder, so no rectified map and no trees (issue 7 skip)
    tree_free = {"rectified", "minmax_min", "minmax_max"} if stem == "open_fog" else set()
    for light, lr in zip(setup.lights, r.lights.values()):
        assert lr.kind == light.kind
        passes = sorted({k.split("/")[0] + "/" if k[1:2] == "/" else "" for k in lr.stages})
        assert passes == ([""] if len(light.passes()) == 1 else ["b/", "g/", "r/"]), passes
        for pre in passes:
            st = {k[len(pre):]: lr.stages[k] for k in lr.stages if k.startswith(pre)}
            assert ("minmax" in lr.skipped or pre + "minmax" in lr.skipped) == bool(tree_free)
            tables = set() if light.kind != "directional" else {   # the sun: closed form
                "lowrank_A", "lowrank_G", "singular_values"}
            assert not tables or "tables" not in st and "closed form" in lr.skipped["lowrank"]
            missing = [k for k in STAGES if k not in st and k not in tree_free | tables
                       and k not in ("depth", "surface")]       # the camera pass's
            assert not missing, missing
            for k in PER_RAY[2:]:
                assert st[k].shape[:2] == (24, 24), k
            S = st["alphas"].shape[0]
            if not tree_free:
                n = st["rectified"].shape[1]     # fewer when no visible point needs them all
                assert st["rectified"].shape == (S, n) and n <= 256 and n & (n - 1) == 0
                assert st["minmax_min"].shape == (S, 2 * n)
            assert not np.any(st["unfinished"])
            assert light.weighted == ("spot_weight" in st)
        assert all(k in lr.timings and lr.timings[k] >= 0 for k in TIMINGS[1:-1]
                   if k not in lr.skipped), lr.timings
    assert r.timings["total"] >= r.timings["depth"] and r.timings["image"] >= 0
    stages = sum(v for k, v in r.timings.items() if k != "total")   # "image": the rest
    assert stages == pytest.approx(r.timings["total"], rel=1e-9), r.timings
    assert r.settings["gamma_samples"] == 256


def test_render_accepts_paths_dicts_and_scenes(scene_path):
    a = render(scene_path("open_fog"), Settings(slices=32, gamma_samples=64))
    assert a.image.shape == (256, 256, 3)
    d = scene_dict(camera_dict((0, 1, 4), (0, 0.5, 0), width=12, height=10),
                   point_light((0.5, 2.0, 0.0)), floor=floor_dict())
    b = render(d, Settings(slices=32, gamma_samples=64))
    c = render(setup_of(d).scene, Settings(slices=32, gamma_samples=64))
    assert b.image.shape == (10, 12, 3)
    np.testing.assert_allclose(b.image, c.image, rtol=1e-5, atol=1e-8)


def test_no_medium_or_no_scattering_skips_inscatter():
    d = scene_dict(camera_dict((0, 1, 4), (0, 0.5, 0), width=12, height=10, medium=False),
                   point_light((0.5, 2.0, 0.0)), floor=floor_dict())
    r = render(d)
    assert "inscatter" in r.skipped and np.all(r.inscatter == 0) and r.surface.max() > 0
    d["camera"]["medium"] = {"type": "homogeneous", "sigma_t": 0.3, "albedo": 0.0}
    r = render(d)
    assert "inscatter" in r.skipped and np.all(r.inscatter == 0)


# ------------------------------------------------------------------------------------------
# Settings
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("field,value", [("slices", 0), ("slices", -3), ("slices", 2.5),
                                         ("gamma_samples", 1000), ("gamma_samples", 1),
                                         ("rank", 0), ("rank", 65), ("rectification", "x"),
                                         ("slice_interpolation", "cubic"), ("subpixels", 0),
                                         ("shadow_map_size", 0), ("kernel_grid", (1, 64)),
                                         ("table_samples", 1), ("slice_spacing", 0.0),
                                         ("validate", True), ("surface_refine", 0),
                                         ("table_tolerance", 1.0), ("traversal", "bfs")])
def test_settings_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=rf"Settings\.{field}\b"):
        Settings(**{field: value})


def test_rank_bound_follows_the_kernel_grid():
    Settings(rank=16, kernel_grid=(16, 32))
    with pytest.raises(ValueError, match=r"Settings\.rank"):
        Settings(rank=17, kernel_grid=(16, 32))


def test_a_preset_replaces_its_fields_and_keeps_the_base_s():
    from epi_scatter.pipeline import PRESET_LEVELS, PRESETS
    assert list(PRESETS) == list(PRESET_LEVELS) and Settings().gamma_samples == 1024
    base = Settings(subpixels=2, validate="off")
    for name, fields in PRESETS.items():
        for s, b in ((Settings.preset(name, base), base), (Settings.preset(name), Settings())):
            for f in dataclasses.fields(Settings):
                assert getattr(s, f.name) == fields.get(f.name, getattr(b, f.name)), (name, f)
    with pytest.raises(ValueError, match="preset 'fast': supported: draft, standard, reference"):
        Settings.preset("fast")


# ------------------------------------------------------------------------------------------
# Slice interpolation, sub-pixels, resampling
# ------------------------------------------------------------------------------------------
def test_nearest_and_linear_slices(small_setup):
    fog = small_setup("open_fog", 16)
    lin = render(fog, Settings(slice_interpolation="linear"))
    near = render(fog, Settings(slice_interpolation="nearest"))
    np.testing.assert_allclose(near.inscatter, lin.inscatter, rtol=1e-5)   # nothing to blend
    shafts = small_setup("shafts_point", 16)
    lin = render(shafts, Settings(slice_interpolation="linear", gamma_samples=256))
    near = render(shafts, Settings(slice_interpolation="nearest", gamma_samples=256))
    assert np.all(np.isfinite(near.image)) and np.all(near.image >= 0)
    diff = np.abs(near.inscatter - lin.inscatter)
    assert diff.max() > 0                                      # the setting is used
    assert diff.mean() < 0.1 * lin.inscatter.mean()


@pytest.mark.parametrize("n", [64, 100])
def test_linear_slices_across_the_seam(scene_path, n):
    """No occluder: linear and nearest slices must agree, also for the pixels between the last
    slice and slice 0 (alpha ~ +-pi) on the full circle. (For the slice counts that hit the
    float32 trap of Slices.index see test_radiance.py::test_closed_form_across_the_seam.)"""
    setup = load_scene(scene_path("open_fog"), res=32)
    lin = render(setup, Settings(slices=n, gamma_samples=64))
    near = render(setup, Settings(slices=n, gamma_samples=64, slice_interpolation="nearest"))
    seam = lin.stages["slice"] > n - 1
    assert seam.any()
    np.testing.assert_allclose(lin.inscatter, near.inscatter, rtol=1e-5)


def test_subpixels_equal_box_filtered_double_resolution(scene_path):
    """2 x 2 sub-pixel rays at 16 x 16 are exactly the pixel centres of 32 x 32, box filtered
    (without the refinement of the surface and in-scatter at edges, which sample finer)."""
    s = Settings(slices=200, gamma_samples=256, sample_spacing=0)   # the same rays: per ray
    sub = render(load_scene(scene_path("shafts_point"), res=16),
                 dataclasses.replace(s, subpixels=2, surface_refine=1, inscatter_refine=1))
    full = render(load_scene(scene_path("shafts_point"), res=32), s)
    assert sub.image.shape == (16, 16, 3) and sub.stages["depth"].shape == (16, 16, 4)
    box = full.image.reshape(16, 2, 16, 2, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(sub.image, box, rtol=1e-4, atol=1e-6 * box.max())


def test_inscatter_refinement_is_the_finer_grid(scene_path):
    """2 x 2 sub-pixel rays refined 4 x 4 at edges: a refined pixel's in-scatter is the mean of
    the 8 x 8 grid (the rays of subpixels=8), any other keeps its 2 x 2 mean."""
    setup = load_scene(scene_path("shafts_point"), res=64)
    s = Settings(slices=200, gamma_samples=256, sample_spacing=0, surface_refine=1)
    ref = render(setup, dataclasses.replace(s, subpixels=2, inscatter_refine=4))
    coarse, fine = (render(setup, dataclasses.replace(s, subpixels=k, inscatter_refine=1))
                    for k in (2, 8))
    tol = dict(rtol=1e-4, atol=1e-6 * fine.inscatter.max())
    changed = ~np.all(np.isclose(ref.inscatter, coarse.inscatter, **tol), axis=2)
    assert 20 <= changed.sum() <= ref.parts["inscatter_refined"] < changed.size / 2
    np.testing.assert_allclose(ref.inscatter[changed], fine.inscatter[changed], **tol)
    assert "inscatter_refined" not in coarse.parts


def test_resample_mode(small_setup):
    setup = small_setup("shafts_point", 16)
    tr = render(setup, Settings(gamma_samples=256))
    rs = render(setup, Settings(gamma_samples=256, rectification="resample", shadow_map_size=512))
    assert rs.stages["shadow_map"].shape == (6, 512, 512)
    assert "shadow_map" in rs.timings and "shadow_map" not in tr.stages
    assert np.all(np.isfinite(rs.image)) and np.all(rs.image >= 0)
    from validation import metrics
    assert metrics.compute("relmse", tr.inscatter, rs.inscatter) < 1e-3


# ------------------------------------------------------------------------------------------
# Accuracy against the validation oracle
# ------------------------------------------------------------------------------------------
def test_accuracy_vs_oracle_shafts_point(small_setup):
    """shafts_point at 32 x 32, default settings: in-scatter relMSE vs the quadrature oracle
    (1024 steps, pixel centres). Measured 2.19e-4 at 8b81542 (full image 2.07e-4); 1.56e-4 at
    c9f48dd; 1.4e-5 at 826803e (exact edges, 1 px slices; 'nearest' slices 4.1e-4); 1.1e-4 at
    59c86ab; 2.1e-4 with an earlier pipeline and oracle.
    """
    from validation import metrics
    from validation.oracle import render_oracle
    setup = small_setup("shafts_point", 32)
    ref = render_oracle(setup, steps=1024, subpixels=1)
    r = render(setup)
    assert metrics.compute("relmse", ref.inscatter, r.inscatter) <= 2e-4


@pytest.mark.parametrize("subpixels", [1, 3])
def test_ray_exactly_through_the_light_is_finite(subpixels):
    """Epipole on a (sub)pixel centre (9x9 image, light on the optical axis, odd subpixel
    grid): one ray has beta = 0, where the halo 1/sin(beta) is infinite. A pixel-centre ray
    (point sample) is evaluated at beta = 1e-6 rad: finite. Supersampled, the ray's cell takes
    the cell average of 1/beta (2/p, p the cell's angular radius), which keeps the pixel within
    a few times its neighbours."""
    cam = camera_dict((0.0, 0.0, 6.0), (0.0, 0.0, 0.0), fov=40, width=9, height=9,
                      sigma_t=0.1, albedo=0.8)
    r = render(setup_of(scene_dict(cam, point_light((0.0, 0.0, 2.0), 10.0))),
               Settings(subpixels=subpixels))
    ins = r.inscatter[..., 0]
    assert np.all(np.isfinite(ins)) and ins[4, 4] == ins.max()
    ring = max(ins[3, 4], ins[5, 4], ins[4, 3], ins[4, 5])
    if subpixels > 1:
        assert ring < ins[4, 4] < 10 * ring, (ins[4, 4], ring)


@pytest.mark.parametrize("inside", ["camera", "light"])
def test_everything_shadowed_is_exactly_dark(inside):
    """Named degenerate cases: the camera enclosed by a sphere with the light outside, or the
    light inside a closed sphere (an occluder around the light): no medium point and no
    surface the camera sees is lit. The surface term (exact shadow rays) is exactly 0; the
    in-scatter leaks only through the discretisation at the sphere's silhouette: measured
    2.3e-4 (camera inside) and 1.6e-4 (light inside) of the unshadowed in-scatter's maximum."""
    from conftest import sphere_dict
    cam = camera_dict((0.0, 0.0, 6.0), (0.0, 0.0, 0.0), fov=50, width=16, height=16,
                      sigma_t=0.2, albedo=0.8)
    light = (0.0, 0.0, 2.0) if inside == "light" else (0.0, 3.0, 0.0)
    shell = sphere_dict(light if inside == "light" else (0.0, 0.0, 6.0), 0.5)
    r = render(setup_of(scene_dict(cam, point_light(light, 10.0), shell=shell)))
    free = render(setup_of(scene_dict(cam, point_light(light, 10.0))))
    assert np.all(np.isfinite(r.image)) and r.surface.max() == 0.0
    leak = r.inscatter.max() / free.inscatter.max()
    assert leak <= 1e-3, leak


# ------------------------------------------------------------------------------------------
# Skips (issue 7): each is taken where the scene allows it, not taken where it would change
# the result, and the image matches the render with every skip disabled (Settings.skips).
# ------------------------------------------------------------------------------------------
def _room(sigma_t=0.1, g=None, width=32):
    """Inside a closed spherical room (radius 4), the camera faces the near wall with the point
    light behind it and a ball in between: every camera ray hits the wall within 1.6."""
    room = dict(sphere_dict((0, 0, 0), 4.0), flip_normals=True)
    return setup_of(scene_dict(camera_dict((0, 0, 2.5), (0, 0, 4), width=width, height=width,
                                           sigma_t=sigma_t, g=g),
                               point_light((0, 1.5, 0)), room=room,
                               ball=sphere_dict((0.3, 0.6, 3.2), 0.2)))


def _both(setup, **kw):
    """Renders with and without skips; each ray integrated itself and every light ray traced
    in both (the epipolar sampling and the chords have their own tests, in
    test_epipolar_sampling.py and test_rectify.py)."""
    kw.setdefault("sample_spacing", 0)
    kw.setdefault("rectify_step", 1)
    return render(setup, Settings(**kw)), render(setup, Settings(skips=False, **kw))


def _rel(a, b):
    return float(np.abs(a.inscatter - b.inscatter).max() / b.inscatter.max())


def test_skip_gamma_samples_beyond_the_farthest_visible_point():
    """The room's farthest wall point is at gamma 0.34 of 0.98: the rectified map keeps the
    default spacing over the 64 samples that reach it, and the light rays of each slice
    beyond its own farthest point are not traced (B = +inf, never reached). Same samples, so
    the maps agree where traced; the tables' u range shrinks too (bound 1e-4 of the maximum,
    rank fixed here to compare the ranges alone)."""
    on, off = _both(_room(), gamma_samples=128, table_tolerance=0.0)
    assert {"gamma samples", "rectified rays", "table range"} <= set(on.skipped)
    n = on.stages["rectified"].shape[1]
    assert n == 64 and off.stages["rectified"].shape[1] == 128
    B_on, B_off = on.stages["rectified"], off.stages["rectified"][:, :n]
    traced = np.isfinite(B_on)
    assert 0.3 < 1 - traced.mean() < 0.7
    np.testing.assert_array_equal(B_on[traced], B_off[traced])
    assert _rel(on, off) <= 1e-4
    shafts = render(load_scene(_scene("shafts_point"), res=16)).skipped
    assert "gamma samples" not in shafts and "table range" not in shafts   # sky: u reaches 1


def test_gamma_samples_spacing_and_open_end():
    """``light_pass._gamma_samples``: the default spacing where the needed range holds at
    least 1 / MIN_SHARE of the samples (a visible range of 0.34 of 0.98: 64 of 128 at 0.98 /
    128, as ``test_skip_gamma_samples_beyond_the_farthest_visible_point`` renders it), finer
    below (a far light: 1 / MIN_SHARE of the samples over it), and only up to ``gamma_open``
    where the light rays beyond it miss every shape."""
    from epi_scatter.light_pass import MIN_SHARE, _gamma_samples
    s = Settings(gamma_samples=128)
    m = 128 // MIN_SHARE
    assert _gamma_samples(s, 0.34, 0.98, True) == (64, 64 * 0.98 / 128)
    assert _gamma_samples(s, 0.34, 0.98, False) == (128, 0.98)
    n, top = _gamma_samples(s, 0.004, 0.98, True)
    assert n == m and top == pytest.approx(0.004)
    assert _gamma_samples(s, 0.004, 0.98, False) == (128, pytest.approx(0.004 * MIN_SHARE))
    assert _gamma_samples(s, 1.5, 3.0, True, gamma_open=0.004) == (m, pytest.approx(0.004))
    assert (_gamma_samples(s, 0.003, 0.98, True, gamma_open=0.004)
            == _gamma_samples(s, 0.003, 0.98, True))


@pytest.mark.parametrize("kind", ["point", "spot"])
def test_far_light_resolved_or_warned(kind):
    """A light 3700 away, below the floor's plane (sigma_t D = 34), its light reaching the fog
    past the floor's edge, half the rays to the far clip: the point light's map spans only
    the shapes (``rectify.shapes_gamma``) and is within 1e-5 of the converged oracle, no
    warning. A spot there (3 degree cone) must cover the rays beyond the shapes (its weight
    varies there), the shapes span 1.5 cells: it warns "coarse visibility" with the figure,
    and rightly (relMSE 8.0e-4), and "visibility error" with its figure (7.8e-4)."""
    from validation import stress
    from validation.oracle import load_setup
    L = (3110.0, -2082.0, 165.8)
    light = point_light(L, 5e6) if kind == "point" else spot_light(L, (0, 0, 0), 5e6, 3.0, 2.0)
    d = scene_dict(camera_dict((0.0, 0.0, 6.0), (0.0, 0.3, 0.0), fov=50, width=12, height=12,
                               sigma_t=0.009, albedo=0.8), light,
                   floor=floor_dict(5.0, -1.0), ball=sphere_dict((0.3, 0.2, 0.5), 0.4))
    r = render(setup_of(d))
    ref = stress.converged_reference(load_setup(d), 256, np.ones((12, 12), bool), 0.0)[0]
    err = stress.floored_relmse(ref, r.inscatter, 0.0)
    if kind == "point":
        assert not r.warnings and err <= 1e-5, (r.warnings, err)
    else:
        assert set(r.warnings) == {"coarse visibility", "visibility error"} and "1.5" in \
            r.warnings["coarse visibility"] and err > 2e-4, (r.warnings, err)


def _scene(stem):
    return str(SCENE_DIR / f"{stem}.xml")


def test_skip_tree_walk_where_the_roots_are_uniform():
    """Rays whose slices' roots are all lit or all shadowed are not traversed; the traversal
    takes such roots whole (one iteration), so the sums are the same (float32 reordering).
    The other rays walk the same nodes, but for a node that straddles gamma_max where the
    skips leave B = +inf beyond the slice's farthest visible point ("rectified rays"): it may
    then be mixed where the traced map is uniform, or the reverse (measured: 1 ray of 1024,
    2 more iterations, with 64 slices; the auto count at 32 px, the slices of a MIN_FILM
    film, gives each slice fewer rays, so more nodes straddle its farthest point: 4 %)."""
    setup = load_scene(_scene("shafts_point"), res=32)
    on, off = _both(setup, gamma_samples=256, slices=64)
    skipped = on.stages["iterations"] == 0
    assert 0 < skipped.sum() < skipped.size
    assert str(int(skipped.sum())) in on.skipped["tree walk"]
    assert np.all(off.stages["iterations"][skipped] == 1)            # root taken whole
    same = on.stages["iterations"][~skipped] == off.stages["iterations"][~skipped]
    assert same.mean() >= 0.99
    np.testing.assert_array_equal(on.stages["intervals"], off.stages["intervals"])
    assert _rel(on, off) <= 1e-6
    few = render(load_scene(_scene("colonnade"), res=32), Settings(gamma_samples=256,
                                                                   sample_spacing=0))
    assert "tree walk" not in few.skipped             # < 1/8 of its rays are uniform: the
    assert np.all(few.stages["iterations"] >= 1)      # compaction would not pay, all walk


def test_skip_rectified_map_and_trees_without_occluders():
    setup = load_scene(_scene("open_fog"), res=24)
    on, off = _both(setup)
    assert {"rectify", "minmax"} <= set(on.skipped) and "rectified" not in on.stages
    assert "rectify" not in off.skipped and "rectified" in off.stages
    assert np.all(on.stages["iterations"] == 0)
    assert _rel(on, off) <= 1e-6
    assert "rectify" not in render(_room(), Settings(gamma_samples=64)).skipped


def test_skip_rank_where_the_kernel_allows_it():
    """light_behind's kernel is nearly rank 2 (row error <= 1e-3 at rank 2): measured image
    difference 8e-5 of the maximum; bound: the tolerance."""
    on, off = _both(load_scene(_scene("light_behind"), res=24))
    assert on.parts["lowrank"].ranks == (2,) and off.parts["lowrank"].ranks == (4,)
    assert _rel(on, off) <= 1e-3
    assert render(load_scene(_scene("shafts_point"), res=16)).parts["lowrank"].ranks == (4,)


def test_skip_attenuation_in_a_nearly_clear_room():
    """sigma_t (2 t_max + D) = 6e-5 bounds sigma_t (t + r) on every visible path, so the
    isotropic attenuation-free closed form is within 6e-5 of the attenuated render (relative;
    the u ranges of both renders are the same)."""
    on = render(_room(sigma_t=1e-5), Settings(gamma_samples=128))
    off = render(_room(sigma_t=1e-5), Settings(gamma_samples=128, table_tolerance=0.0))
    assert "attenuation" in on.skipped and on.parts["lowrank"].exact
    assert off.parts["lowrank"].exact is None
    assert float(np.abs(on.inscatter / off.inscatter - 1).max()) <= 6e-5
    assert "attenuation" not in render(_room(sigma_t=1e-2), Settings(gamma_samples=64)).skipped
    assert "attenuation" not in render(_room(sigma_t=1e-5, g=0.5), Settings(gamma_samples=64)).skipped


def test_frame_cache_reuses_the_shadow_map_for_a_moving_camera():
    """Resample mode: the shadow map of a light does not depend on the camera; moving the
    sensor keeps the cached map, and each frame equals an uncached render of that camera."""
    setup = _room()
    settings = Settings(rectification="resample", shadow_map_size=128, gamma_samples=128)
    cache = FrameCache()
    first = render(setup, settings, cache)
    assert "shadow_map" not in first.skipped and not cache.hits
    params = mi.traverse(setup.scene)
    key = next(k for k in params.keys() if k.endswith("to_world") and "camera" in k)
    params[key] = mi.ScalarTransform4f().look_at(origin=[0.4, 0.2, 2.4], target=[0, 0, 4], up=[0, 1, 0])
    params.update()
    moved = load_scene(setup.scene)
    second = render(moved, settings, cache)
    assert "reused" in second.skipped["shadow_map"] and cache.hits == {"shadow_map": 1}
    np.testing.assert_array_equal(second.image, render(moved, settings).image)
    assert not np.array_equal(second.image, first.image)
    third = render(moved, settings, cache)                # same camera: the tables too
    assert cache.hits == {"shadow_map": 2, "lowrank": 1, "slices": 1}
    np.testing.assert_array_equal(third.image, second.image)


def test_a_render_without_a_cache_reuses_the_tables_and_slices_silently():
    """Without a FrameCache the tables and slices of a still frame are reused
    (``KEYED_BY_INPUTS``): the second Result is the first (image bitwise, skips alike); a
    moved camera builds its own slices."""
    from epi_scatter.pipeline import KEYED_BY_INPUTS
    setup = _room(width=16)
    first = render(setup)
    hits = dict(KEYED_BY_INPUTS.hits)
    second = render(setup)
    assert {k: KEYED_BY_INPUTS.hits.get(k, 0) - hits.get(k, 0) for k in ("lowrank", "slices")} \
        == {"lowrank": 1, "slices": 1}
    np.testing.assert_array_equal(second.image, first.image)
    assert second.skipped == first.skipped and second.warnings == first.warnings
    params = mi.traverse(setup.scene)
    key = next(k for k in params.keys() if k.endswith("to_world") and "camera" in k)
    params[key] = mi.ScalarTransform4f().look_at(origin=[0.4, 0.2, 2.4], target=[0, 0, 4], up=[0, 1, 0])
    params.update()
    hits = dict(KEYED_BY_INPUTS.hits)
    render(load_scene(setup.scene))
    assert KEYED_BY_INPUTS.hits.get("slices", 0) == hits.get("slices", 0)


def test_skips_disabled_runs_every_stage():
    r = render(load_scene(_scene("open_fog"), res=16), Settings(skips=False))
    assert set(r.skipped) == {"shadow_map"}                 # trace mode has no shadow map
    assert r.parts["lowrank"].ranks == (4,) and np.all(r.stages["iterations"] >= 1)


def test_light_ray_chords_are_a_skip():
    """By default a point light in a scene where ``rectify.chords_pay`` (facing_light) takes
    chords over the free intervals (reported); skips=False and rectify_step=1 trace every
    light ray; the images agree (the chords are exact to float32; measured: equal at 64x64;
    bound 1e-6 of the maximum)."""
    setup = load_scene(_scene("facing_light"), res=64)
    on, off = render(setup), render(setup, Settings(skips=False))
    one = render(setup, Settings(rectify_step=1))
    cells = on.parts["rectified"].n_slices * on.parts["rectified"].n_gamma
    assert "light rays" in on.skipped and on.parts["rectified"].traced < 0.5 * cells
    assert "light rays" not in off.skipped and off.parts["rectified"].traced == cells
    assert "light rays" not in one.skipped
    assert np.abs(on.inscatter - one.inscatter).max() <= 1e-6 * one.inscatter.max()


# ------------------------------------------------------------------------------------------
# Invalid stage data is reported (Settings.validate)
# ------------------------------------------------------------------------------------------
def test_rays_on_a_corrupt_slice_are_reported(monkeypatch):
    """A NaN in one slice's tree (checked with validate="trees"; the default "map" checks the
    rectified map only, the trees being built from it): the image stays finite, the rays that
    read that slice (one of the two around them) are flagged in stages['corrupt'] and counted
    in the warning."""
    import epi_scatter.light_pass as P
    from epi_scatter.minmax import MinMaxTree
    setup = load_scene(_scene("shafts_point"), res=24)
    bad = 40
    build = P.build_tree

    def spoilt(rect, **kw):
        t = build(rect, **kw)
        nodes = np.array(t.nodes)
        nodes[2 * (bad * 2 * t.n_leaves + 3)] = np.nan
        return MinMaxTree(mi.Float(nodes), t.n_slices, t.n_leaves)
    monkeypatch.setattr(P, "build_tree", spoilt)
    r = render(setup, Settings(gamma_samples=256, validate="trees"))
    assert np.all(np.isfinite(r.image)) and np.all(r.image >= 0)
    assert "corrupt stage data" not in render(setup, Settings(gamma_samples=256)).warnings
    c = np.floor(r.stages["slice"]).astype(int) % r.stages["alphas"].size
    expect = (c == bad) | ((c + 1) % r.stages["alphas"].size == bad)
    assert expect.any()
    np.testing.assert_array_equal(r.stages["corrupt"], expect)
    assert f"{int(expect.sum())} rays" in r.warnings["corrupt stage data"]
    off = render(setup, Settings(gamma_samples=256, validate="off"))
    assert "corrupt" not in off.stages and not off.warnings


def test_valid_renders_have_no_warnings():
    """At the defaults (relMSE 4.2e-5 against the converged oracle at 16^2); with 256 gamma
    samples the same image is 5.0e-4 off, and warns "visibility error" (5.3e-4)."""
    r = render(load_scene(_scene("spot_window"), res=16))
    assert not r.warnings and not r.stages["corrupt"].any()
    coarse = render(load_scene(_scene("spot_window"), res=16), Settings(gamma_samples=256))
    assert set(coarse.warnings) == {"visibility error"} and not coarse.stages["corrupt"].any()


@pytest.mark.parametrize("stem", ["projector_slide", "gobo_spot", "fog_box_window"])
def test_lights_whose_weight_has_edges_are_checked(stem):
    """A slide, a gobo and a light shining into a fog box (weights with edges): at 16 px
    slices and 128 gamma samples these 16^2 images are 5.1e-4, 4.8e-4 and 1.0e-2 off the
    oracle (4096 steps) and warn "visibility error" (figures 2.5e-4, 7.3e-4, 2.0e-2); at the
    defaults (6.1e-6, 6.4e-6, 9.9e-6) they do not warn."""
    setup = load_scene(_scene(stem), res=16)
    coarse = render(setup, Settings(slice_spacing=16, gamma_samples=128))
    assert "visibility error" in coarse.warnings and coarse.parts["visibility figure"] > 2e-4
    fine = render(setup)
    assert not fine.warnings and fine.parts["visibility figure"] < 1e-4


@pytest.mark.parametrize("stem", ["sun_behind", "chromatic_back"])
def test_blended_slice_edges_are_checked(stem):
    """Blended slices (``resolve_edges=False``) at 32^2: sun_behind 1.0e-3 and chromatic_back
    1.1e-3 off the oracle (4096 steps), their errors on the rays along the shadows' edges;
    the visibility check draws rays by the in-scatter of their mixed leaves and warns; with
    the edges resolved (9.7e-6, 1.1e-5) it does not."""
    setup = load_scene(_scene(stem), res=32)
    blended = render(setup, Settings(resolve_edges=False))
    assert "visibility error" in blended.warnings and blended.parts["visibility figure"] > 2e-4
    assert not render(setup).warnings


def test_the_tables_under_the_shadows_are_checked():
    """The defaults-family case of reports/stress_defaults.json that was silent (12 x 17, a
    light on the view axis 0.84 in front of the camera, sigma_t 5.4, g -0.5: relMSE 1.0e-3
    at rank 4): the unshadowed tables' figure is under 2e-4 (their error against the
    unshadowed in-scatter, far brighter than the shadowed image), the visibility figure far
    under; against the exact kernel over the checked rays' own lit parts the figure is above
    2e-4, and it warns "table error"; at rank 8 (3e-6 off) it does not."""
    from validation import stress
    case = stress.Case("axis_front", (0.0, 0.0, -0.8449493529278369), 5.368910613003852,
                       0.8607014095476777, -0.5006494541622272, None, 1024, 4, 12, 17, True,
                       "trace", defaults=True)
    setup = load_scene(stress.scene_of(case))
    r = render(setup)
    assert "table error" in r.warnings and "lit parts" in r.warnings["table error"]
    assert r.parts["lit figure"] > 2e-4 > r.parts["visibility figure"]
    assert "table error" not in render(setup, Settings(rank=8)).warnings


def test_a_corrupt_rectified_map_is_reported_by_default(monkeypatch):
    """NaN and negative angles in one slice's rectified map (as a broken shadow map gives) are
    found by the default check; the image stays finite and >= 0."""
    import epi_scatter.light_pass as P
    setup = load_scene(_scene("spot_window"), res=24)
    rectify = P.rectify

    def spoilt(*a, **kw):
        rect = rectify(*a, **kw)
        B = np.array(rect.B)
        B[12 * rect.n_gamma + 5: 12 * rect.n_gamma + 9] = [np.nan, -1.0, np.nan, -0.5]
        return dataclasses.replace(rect, B=mi.Float(B))
    monkeypatch.setattr(P, "rectify", spoilt)
    r = render(setup, Settings(gamma_samples=256))
    assert np.all(np.isfinite(r.image)) and np.all(r.image >= 0)
    c = np.clip(np.floor(r.stages["slice"]).astype(int), 0, r.stages["alphas"].size - 1)
    c1 = np.clip(np.floor(r.stages["slice"]).astype(int) + 1, 0, r.stages["alphas"].size - 1)
    np.testing.assert_array_equal(r.stages["corrupt"], (c == 12) | (c1 == 12))
    assert r.stages["corrupt"].any() and "corrupt stage data" in r.warnings


def test_a_new_camera_compiles_few_kernels():
    """Per-frame scalars (camera, light, slices, tables) reach the kernels as opaque values
    (``scene.opaque``): a frame from a camera position no earlier run has seen reuses the
    kernels (measured: 0 of 77 compiled; 16 of 75 before). Where the slice count changes,
    scatters into arrays of that size compile again (Dr.Jit checks a scatter against its
    target's size, a literal): the test fixes it. The position is random, so that Dr.Jit's kernel cache on
    disk has not seen it either, and close, so that the frame has the same structure."""
    import os
    import drjit as dr
    jitter = 0.01 * int.from_bytes(os.urandom(4), "little") / 2**32   # the same structure
    setup = load_scene(scene_dict(camera_dict((0.3, 1.2, 4.0), (0, 0.5, 0), width=48, height=48),
                                  point_light((0, 2, 0)), floor=floor_dict(),
                                  bar={"type": "cube", "to_world": mi.ScalarTransform4f()
                                       .translate([0.0, 1.0, 0.2]).scale([1.0, 0.05, 0.1])}))
    settings = Settings(slices=256)      # the same slice count (array sizes) in both frames
    render(setup, settings)
    moved = load_scene(scene_dict(camera_dict((0.3 + jitter, 1.2, 4.0 - jitter), (0, 0.5, 0),
                                              width=48, height=48),
                                  point_light((0, 2, 0)), floor=floor_dict(),
                                  bar={"type": "cube", "to_world": mi.ScalarTransform4f()
                                       .translate([0.0, 1.0, 0.2]).scale([1.0, 0.05, 0.1])}))
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    try:
        render(moved, settings)
        history = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    jit = [k for k in history if str(k["type"]).endswith("JIT")]
    compiled = [k for k in jit if not k.get("cache_hit")]
    assert len(jit) > 30 and len(compiled) <= 4, (jitter, len(compiled), len(jit))


def _lamps_setup(spot_target=(0.0, 0.0, 0.0), spot_origin=(-1.5, 3.0, -0.5), res=24, **extra):
    """Fog, a floor, a ball and two lights of different kinds: a point and a spot."""
    from conftest import spot_light
    cam = camera_dict((0.0, 1.5, 5.0), (0.0, 0.5, 0.0), fov=55, width=res, height=res,
                      sigma_t=0.2, albedo=0.8)
    return setup_of(scene_dict(cam, point_light((1.2, 2.5, 0.5), 15.0),
                               lamp=spot_light(spot_origin, spot_target, 40.0, cutoff=25,
                                               beam=15),
                               floor=floor_dict(3.0), ball=sphere_dict((0.2, 0.6, 0.0), 0.5),
                               **extra))


def _alone(setup, light_id):
    """The same scene with one of its lights (the other removed from the dict)."""
    from conftest import spot_light
    cam = camera_dict((0.0, 1.5, 5.0), (0.0, 0.5, 0.0), fov=55, width=24, height=24,
                      sigma_t=0.2, albedo=0.8)
    lights = {"light": point_light((1.2, 2.5, 0.5), 15.0),
              "lamp": spot_light((-1.5, 3.0, -0.5), (0.0, 0.0, 0.0), 40.0, cutoff=25, beam=15)}
    d = {"type": "scene", "camera": cam, light_id: lights[light_id],
         "floor": floor_dict(3.0), "ball": sphere_dict((0.2, 0.6, 0.0), 0.5)}
    return setup_of(d)


def test_several_lights_are_the_sum_of_each_alone():
    """Two lights of different kinds: each light's part equals the scene rendered with that
    light alone (the passes share only the camera rays), the parts sum to the in-scatter, the
    surface term sums both; per-light keys are prefixed at the top level."""
    both = render(_lamps_setup())
    assert list(both.lights) == ["light", "lamp"]
    assert [lr.kind for lr in both.lights.values()] == ["point", "spot"]
    for lid in both.lights:
        alone = render(_alone(None, lid))
        np.testing.assert_allclose(both.lights[lid].inscatter, alone.inscatter, rtol=1e-6,
                                   atol=1e-9)
        assert both.lights[lid].skipped == alone.skipped
        assert set(both.lights[lid].stages) == set(alone.stages) - {"depth", "surface"}
        assert f"{lid}/rectified" in both.stages and f"{lid}/radiance" in both.timings
    np.testing.assert_allclose(both.inscatter, sum(lr.inscatter for lr in both.lights.values()),
                               rtol=1e-6, atol=1e-9)
    surf = sum(render(_alone(None, lid)).surface for lid in both.lights)
    np.testing.assert_allclose(both.surface, surf, rtol=1e-5, atol=1e-8)
    assert "rectified" not in both.stages and both.stages["lamp/rectified"].ndim == 2
    assert both.timings["total"] == pytest.approx(sum(
        v for k, v in both.timings.items() if k != "total"))


def test_a_light_that_reaches_no_visible_point_is_skipped():
    """A spot behind the camera pointing away from everything it sees, and a zero-intensity
    lamp: no pass, the reason in ``skipped``, and the image is that of the other light alone."""
    away = _lamps_setup(spot_origin=(-1.5, 3.0, 7.0), spot_target=(-1.5, 10.0, 12.0))
    r = render(away)
    assert "cone misses the view frustum" in r.lights["lamp"].skipped["light"]
    assert "lamp/light" in r.skipped and not r.lights["lamp"].stages
    assert not np.any(r.lights["lamp"].inscatter)
    np.testing.assert_allclose(r.inscatter, render(_alone(None, "light")).inscatter, rtol=1e-6)
    dark = _lamps_setup(dim=point_light((0.0, 2.0, 0.0), 0.0))
    assert render(dark).lights["dim"].skipped["light"] == "reaches no visible point: zero intensity"


def test_a_cone_that_misses_the_surfaces_still_lights_the_fog():
    """A spot aimed over the floor and ball, into the fog in front of them: not skipped."""
    r = render(_lamps_setup(spot_target=(0.0, 3.5, 2.0)))
    assert "light" not in r.lights["lamp"].skipped
    assert np.any(r.lights["lamp"].inscatter > 0)


def test_unsupported_emitters_are_named_in_the_warnings():
    """``Settings(unsupported_emitters="ignore")``: an environment light is left out, and the
    warnings say so; by default the scene is refused."""
    d = {"type": "scene", "camera": camera_dict((0.0, 0.0, 6.0), (0.0, 0.0, 0.0), width=8,
                                                height=8),
         "light": point_light((0.8, 1.2, 0.0), 20.0), "sky": {"type": "constant"}}
    with pytest.raises(epi_scatter.SceneError, match="'sky' is a ConstantBackgroundEmitter"):
        render(d)
    r = render(d, Settings(unsupported_emitters="ignore"))
    assert "'sky' (ConstantBackgroundEmitter)" in r.warnings["ignored emitters"]
    assert np.all(np.isfinite(r.image)) and np.any(r.inscatter > 0)


def _textured_setup(kind, res=24):
    """Unoccluded fog lit by a textured light in front of the camera: a spot with a
    checkerboard, a spot with a coloured 4x4 bitmap (nearest: hard edges), a projector with a
    bitmap (bilinear)."""
    from conftest import spot_light
    T = mi.ScalarTransform4f
    rng = np.random.default_rng(3)
    cam = camera_dict((0.0, 0.0, 6.0), (0.0, 0.0, 0.0), fov=50, width=res, height=res,
                      near_clip=1e-4, sigma_t=0.15, albedo=0.8)
    look = T().look_at(origin=[0.8, 2.5, 0.0], target=[0.0, 0.0, 0.0], up=[0, 0, 1])
    bitmap = mi.Bitmap(rng.random((4, 4, 3)).astype(np.float32))
    lamp = {"checker": dict(spot_light((0.8, 2.5, 0.0), (0, 0, 0), 30.0, cutoff=30, beam=20),
                            texture={"type": "checkerboard", "to_uv": T().scale([5, 5, 1])}),
            "colour": dict(spot_light((0.8, 2.5, 0.0), (0, 0, 0), 30.0, cutoff=30, beam=20),
                           texture={"type": "bitmap", "bitmap": bitmap,
                                    "filter_type": "nearest"}),
            "projector": {"type": "projector", "fov": 40, "scale": 5.0, "to_world": look,
                          "irradiance": {"type": "bitmap", "bitmap": bitmap}}}[kind]
    return setup_of({"type": "scene", "camera": cam, "lamp": lamp})


def textured_quadrature(setup, steps=4096):
    """Brute force for ``_textured_setup``: along each pixel-centre ray from the camera, the
    midpoint rule in the angle gamma at the light (t = D sin g / sin(b + g), dt = d^2 /
    (D sin b) dg: smooth near the light), the light's value at each point from Mitsuba's own
    ``sample_direction`` (texture, falloff, scale: I(d) / d^2), phase 1 / (4 pi), attenuation
    exp(-sigma_t (t + d))."""
    import drjit as dr
    from conftest import camera_directions, film_grid
    cam, med = setup.camera, setup.medium
    em = setup.scene.emitters()[0]
    u, v = film_grid(cam.width, cam.height)
    w = camera_directions(cam, u, v)
    to_l = setup.light.position - cam.origin
    D = np.linalg.norm(to_l)
    beta = np.arccos(np.clip(w @ to_l / D, -1, 1))
    g = (np.arange(steps) + 0.5)[None, :] / steps * (np.pi - beta)[:, None]
    s_bg = np.sin(beta[:, None] + g)
    t, d = D * np.sin(g) / s_bg, D * np.sin(beta)[:, None] / s_bg
    x = (cam.origin + w[:, None, :] * t[..., None]).reshape(-1, 3)
    it = dr.zeros(mi.Interaction3f, len(x))
    it.p = mi.Point3f(*(mi.Float(c) for c in x.T.astype(np.float32)))
    spec = np.asarray(mi.Color3f(em.sample_direction(it, mi.Point2f(0.5), True)[1]))
    spec = spec.T.reshape(len(w), steps, 3)
    f = spec * (d ** 2 * np.exp(-med.sigma_t[0] * (t + d)))[..., None]
    dg = ((np.pi - beta) / steps / (D * np.sin(beta)))[:, None]
    return (med.sigma_s[0] / (4 * math.pi) * dg * f.sum(axis=1)).reshape(cam.height, cam.width, 3)


@pytest.mark.parametrize("kind", ["checker", "colour", "projector"])
def test_textured_lights_vs_quadrature(kind):
    """Textured spots and a projector at 48^2 against the brute force of Mitsuba's own emitter
    values along each view ray (``textured_quadrature``, converged: 2048 and 8192 steps agree
    to 1e-6). In-scatter relMSE (``validation.metrics.relmse``) measured 2.1e-5 / 1.2e-5 /
    1.0e-5 (checker / colour / projector), every ray integrated itself and with the default
    skips alike (no epipolar sampling for textured lights); bound 1e-4. A coloured texture
    runs one pass per channel."""
    from validation.metrics import relmse
    setup = _textured_setup(kind, res=48)
    ref = textured_quadrature(setup, steps=2048)
    assert len(setup.light.passes()) == (1 if kind == "checker" else 3)
    for settings in (Settings(skips=False), Settings()):
        r = render(setup, settings)
        err = relmse(ref, r.inscatter)
        assert err <= 1e-4, (kind, settings.skips, err)


HALF = 1.5   # the fog volume of ``_fog_setup``: the cube |x|, |y|, |z| <= HALF, or that sphere


def _fog_setup(light_pos, camera=(0.0, 1.0, 6.0), shape="cube", res=24, sigma_t=0.6):
    """Fog inside a null-boundary cube or sphere (vacuum outside), a point light, a floor
    below the volume; the sensor carries the interior medium when the camera is inside."""
    T = mi.ScalarTransform4f
    inside = max(abs(c) for c in camera) < HALF if shape == "cube" else \
        np.linalg.norm(camera) < HALF
    cam = camera_dict(camera, (0.0, 0.0, 0.0), fov=50, width=res, height=res, medium=inside,
                      sigma_t=sigma_t, albedo=0.8)
    box = {"type": shape, "bsdf": {"type": "null"}, "to_world": T().scale(HALF),
           "interior": {"type": "homogeneous", "sigma_t": sigma_t, "albedo": 0.8}}
    if shape == "sphere":
        box = {**box, "to_world": T().scale(HALF)}
    return setup_of({"type": "scene", "camera": cam, "light": point_light(light_pos, 20.0),
                     "box": box, "floor": floor_dict(4.0, y=-2.0)})


def _inside_length(shape, o, d, t0, t1):
    """numpy: length of the part of ``o + t d``, t in [t0, t1] (per row), inside the volume."""
    if shape == "cube":
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = (-HALF - o) / d, (HALF - o) / d
        lo = np.nanmax(np.where(np.isnan(a), -np.inf, np.minimum(a, b)), axis=-1)
        hi = np.nanmin(np.where(np.isnan(a), np.inf, np.maximum(a, b)), axis=-1)
    else:
        bq = np.sum(o * d, -1)
        disc = bq * bq - (np.sum(o * o, -1) - HALF ** 2)
        h = np.sqrt(np.maximum(disc, 0))
        lo, hi = np.where(disc > 0, -bq - h, np.inf), np.where(disc > 0, -bq + h, -np.inf)
    return np.maximum(np.minimum(hi, t1) - np.maximum(lo, t0), 0.0), lo, hi


def fog_volume_reference(setup, shape, steps=4096):
    """Brute force (numpy) of ``_fog_setup``: per pixel-centre ray, the in-scatter over its
    part inside the volume by the midpoint rule in gamma (around the light), each point's
    light path attenuated over its own inside length; the floor's direct light attenuated
    over the inside lengths of both paths."""
    from conftest import camera_directions, camera_local_directions, film_grid
    cam, med, light = setup.camera, setup.medium, setup.light
    sig, sig_s, I = med.sigma_t[0], med.sigma_s[0], light.intensity[0]
    u, v = film_grid(cam.width, cam.height)
    w = camera_directions(cam, u, v)
    dz = camera_local_directions(cam, u, v)[:, 2]
    C, L = cam.origin, light.position
    start = float(setup.scene.sensors()[0].near_clip()) / dz
    with np.errstate(divide="ignore", invalid="ignore"):
        tf = np.where(w[:, 1] < 0, (-2.0 - C[1]) / w[:, 1], np.inf)
    pf = C + np.where(np.isfinite(tf), tf, 0)[:, None] * w
    on_floor = np.isfinite(tf) & (np.abs(pf[:, 0]) <= 4) & (np.abs(pf[:, 2]) <= 4)
    depth = np.where(on_floor, tf, 1e4 / dz)
    _, lo, hi = _inside_length(shape, C, w, start, depth)
    t0, t1 = np.maximum(lo, start), np.minimum(hi, depth)
    seg = t1 > t0
    t0, t1 = np.where(seg, t0, 0.0), np.where(seg, t1, 0.0)
    D = np.linalg.norm(L - C)
    beta = np.arccos(np.clip(w @ (L - C) / D, -1, 1))

    def gam(t):
        return np.arctan2(t * np.sin(beta), D - t * np.cos(beta))
    g0, g1 = gam(t0), gam(t1)
    g = g0[:, None] + (np.arange(steps) + 0.5)[None, :] / steps * (g1 - g0)[:, None]
    s_bg = np.sin(beta[:, None] + g)
    t, dl = D * np.sin(g) / s_bg, D * np.sin(beta)[:, None] / s_bg
    x = C + w[:, None, :] * t[..., None]
    to_l = (L - x) / dl[..., None]
    l_light = _inside_length(shape, x, to_l, np.zeros_like(dl), dl)[0]
    f = np.exp(-sig * (t - t0[:, None] + l_light)) / (4 * math.pi)
    ins = sig_s * I * f.sum(1) * (g1 - g0) / steps / (D * np.sin(beta))
    p = C + np.where(on_floor, tf, 0)[:, None] * w
    to_l = L - p
    dist = np.linalg.norm(to_l, axis=1)
    cos = np.maximum(to_l[:, 1] / dist, 0)
    l_cam = _inside_length(shape, C, w, start, np.where(on_floor, tf, 0))[0]
    l_lit = _inside_length(shape, p, to_l / dist[:, None], np.zeros_like(dist), dist)[0]
    srf = np.where(on_floor, 0.6 / math.pi * cos * I / dist ** 2 * np.exp(-sig * (l_cam + l_lit)), 0)
    shape3 = (cam.height, cam.width, 1)
    return (np.repeat(ins.reshape(shape3), 3, 2), np.repeat(srf.reshape(shape3), 3, 2),
            (np.abs(np.abs(pf[:, 0]) - 4) > 0.05).reshape(cam.height, cam.width))


@pytest.mark.parametrize("case", ["light inside", "light outside", "camera inside", "sphere"])
def test_fog_volume_vs_brute_force(case):
    """Fog bounded by a null cube or sphere (vacuum outside) against the numpy brute force:
    in-scatter only inside, each path attenuated over its inside part, the boundary neither
    shading nor occluding. Bounds: in-scatter relMSE 1e-4, the floor's surface term within
    1e-4 (away from the floor's edge). Measured (per ray / default skips): light inside
    3.6e-7 / 3.8e-7, light outside shining in 3.8e-5 / 1.2e-5, camera inside 2.1e-8,
    sphere (light outside) 4.0e-5 / 3.8e-5; surface within 2.9e-6."""
    from validation.metrics import relmse
    light, camera, shape = {"light inside": ((0.3, 0.5, 0.2), (0.0, 1.0, 6.0), "cube"),
                            "light outside": ((2.5, 3.0, 0.5), (0.0, 1.0, 6.0), "cube"),
                            "camera inside": ((0.3, 0.5, 0.2), (0.2, 0.6, 1.2), "cube"),
                            "sphere": ((2.5, 3.0, 0.5), (0.0, 1.0, 6.0), "sphere")}[case]
    setup = _fog_setup(light, camera, shape)
    ins, srf, robust = fog_volume_reference(setup, shape)
    for settings in (Settings(skips=False), Settings()):
        r = render(setup, settings)
        err = relmse(ins, r.inscatter)
        assert err <= 1e-4, (case, settings.skips, err)
    np.testing.assert_allclose(r.surface[robust], srf[robust], rtol=1e-4, atol=1e-7)


def test_a_medium_thousand_optical_depths_thick_before_the_near_clip_stays_finite():
    """A light 3e-4 from the camera in a medium of sigma_t 7.7e4 (the stress case that gave an
    inf pixel, then a zeroed one with a "near-clip overflow" warning): rays start 770 optical
    depths into the medium; the tables' rows start at the near clip (``lowrank.Start``), the
    kernel there underflows float64 (``lowrank.KERNEL_FLOOR``), and the in-scatter is the
    oracle's, 0 in float32, and the tables' check (``envelope.table_error``) finds nothing
    to warn of."""
    from validation import stress
    from validation.oracle import load_setup, render_oracle
    case = stress.Case("close", (1.344e-4, -8.73e-5, 5.9996758), 76666.79, 0.0439, 0.546, 15,
                       4096, 16, 10, 15, False, "trace")
    r = render(load_scene(stress.scene_of(case)), stress.settings_of(case))
    ref = render_oracle(load_setup(stress.scene_of(case)), steps=64, shadow_epsilon=0.0)
    assert np.all(np.isfinite(r.image))
    assert np.array_equal(r.inscatter, ref.inscatter.astype(np.float32)) and not r.warnings
    assert not render(fog_setup()).warnings


NEAR_CASES = {   # seed-0 stress cases (``stress.random_case``) of the near-clip class
    "inside, 3e69": ((-1.6541e-4, 1.9457e-4, 5.9995199), 5777.875, 0.6235, -0.3534, 1271, 128,
                     16, 16, 13, False, "resample"),
    "inside, 1.8e19": ((-2.35814e-3, -4.90737e-3, 6.00055957), 4229.141, 0.8259, 0.6396, 10, 4,
                       10, 1, 5, True, "trace"),
    "inside, 2.6e4": ((-8.2802e-5, 1.59122e-3, 5.99992325), 3501.753, 0.7116, 0.6813, 281, 32,
                      10, 10, 15, False, "trace"),
    "outside, 0.16": ((1.713844e-2, 1.671453e-2, 6.01333888), 865.197, 0.4655, -0.1196, 22, 512,
                      2, 1, 11, False, "trace"),
}


@pytest.mark.parametrize("name", NEAR_CASES)
def test_near_clip_stress_cases_within_their_bound(name):
    """The light inside the near-clip sphere (D = 5.4e-4 .. 5.4e-3, sigma_t near = 35 .. 58) and
    just outside it (D = 0.024, sigma_t near = 8.7): relMSE against the oracle 3e69, 1.8e19,
    2.6e4 and 0.16 when the render multiplied the tables by exp(sigma_t start) (reports/
    stress_summary.md before the rows started at the near clip); now within each case's bound.
    The tables' check (``envelope.table_error``) warns only of the rank-2 case: its tables
    measure relMSE 2.1e-3 (above 2e-4; its stress bound, rank 2..3, is 0.1)."""
    from validation import stress
    case = stress.Case("close", *NEAR_CASES[name])
    rec = stress.check_case(case, steps=256)
    assert rec["ok"] and rec["relmse"] <= rec["bound"], rec
    warnings = render(load_scene(stress.scene_of(case)), stress.settings_of(case)).warnings
    assert set(warnings) == ({"table error"} if case.rank == 2 else set()), warnings


def test_a_near_clip_start_off_the_light_plane_is_named():
    """A 1 x 4 image (fov 50 deg across its one column: rays up to 54 deg off the view axis)
    with the light 9e-3 from the camera, 38 deg off the view axis, sigma_t near = 36: the rays
    at one beta start up to 24 optical depths apart, which rows normalised at ``Start``'s
    bound cannot follow (relMSE 2.9e6 against the oracle): the warning names it with its
    figure, the tables' measured relMSE (``envelope.table_error``)."""
    from validation import stress
    case = stress.Case("close", (5.31462e-3, 1.67794e-3, 5.9929613), 3552.951, 0.9684, -0.8629,
                       556, 16, 14, 1, 4, True, "trace")
    r = render(load_scene(stress.scene_of(case)), stress.settings_of(case))
    warning = r.warnings["table error"]
    assert "relMSE" in warning and float(warning.split("relMSE of ")[1].split()[0]) > 1e5
