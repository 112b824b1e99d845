"""The sun's pass (epi_scatter/sun_pass.py) against slow, obviously correct twins: the lit test
``beta < B(s)`` against shadow rays traced from points of the slice planes, the antiderivative
``H`` against midpoint quadrature of the exact ``l(t)``, and whole renders against a march
along every view ray (shadow ray and exact sun path at each of many midpoints)."""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import epi_scatter
from conftest import camera_dict, diffuse, floor_dict, medium_dict
from epi_scatter.depth import trace_camera
from epi_scatter.lowrank import phase_hg
from epi_scatter.pipeline import Settings, _fog
from epi_scatter.scene import load_scene, vec3
from epi_scatter.sun_pass import SunPath, rectify_sun, sun_frame, top
from epi_scatter.epipolar import screen_slices
from epi_scatter.volume import ray_interval

T = mi.ScalarTransform4f
SUN = [0.35, -0.55, 1.0]          # the way the light travels


def fog(g=0.3, sigma_t=0.3):
    return medium_dict(sigma_t=sigma_t, albedo=0.8, g=g)


def sun_scene(volume="cube", sun=SUN, origin=(0, 1.5, 6), target=(0, 1.5, 0), res=24,
              inside=True, g=0.3, sigma_t=0.3):
    f = fog(g, sigma_t)
    d = {"type": "scene",
         "camera": camera_dict(origin, target, fov=60, width=res, height=res, medium=False),
         "sun": {"type": "directional", "direction": list(sun),
                 "irradiance": {"type": "rgb", "value": [3.0, 2.0, 1.0]}},
         "floor": floor_dict(half=12.0),
         "post1": {"type": "cube", "bsdf": diffuse(),
                   "to_world": T().translate([-1, 2, -2]).scale([0.3, 2, 0.3])},
         "post2": {"type": "cube", "bsdf": diffuse(),
                   "to_world": T().translate([1, 2, -3]).scale([0.3, 2, 0.3])},
         "roof": {"type": "rectangle", "bsdf": diffuse(),
                  "to_world": T().translate([0, 3, -4]).scale(1.5)}}
    if volume == "cube":
        d["fog"] = {"type": "cube", "bsdf": {"type": "null"}, "interior": f,
                    "to_world": T().translate([0, 2.5, 0]).scale([7, 2.4, 7.5])}
    else:
        d["fog"] = {"type": "sphere", "center": [0, 1.5, -1], "radius": 7.5,
                    "bsdf": {"type": "null"}, "interior": f}
    if inside:
        d["camera"]["medium"] = f
    return d


def load(d):
    scene = mi.load_dict(d, optimize=False)
    return load_scene(scene)


def midpoints(t0, t1, steps):
    """(ray, t, h) of ``steps`` midpoints on each segment ``[t0, t1]``, one lane each."""
    idx = dr.arange(mi.UInt32, dr.width(t0) * steps)
    ray = idx // steps
    a, b = dr.gather(mi.Float, t0, ray), dr.gather(mi.Float, t1, ray)
    h = (b - a) / steps
    return ray, a + (mi.Float(idx % steps) + 0.5) * h, a, h


def sun_path(volume, x, axis):
    """Exact length of the sun ray from ``x`` inside the convex ``volume``."""
    chord = ray_interval(volume, x, dr.zeros(mi.Vector3f, dr.width(x)) + vec3(axis),
                         -dr.inf, dr.inf)
    return dr.select(chord.hit, dr.maximum(chord.t_out, 0.0), 0.0)


def march(setup, steps=1024):
    """In-scatter of every pixel-centre ray by ``steps`` midpoints over its fog segment: the
    shadow ray towards the sun and the exact sun path ``l`` in the volume at each."""
    rays = trace_camera(setup)
    t0, t1 = _fog(setup, rays.direction, rays.start, rays.depth)
    med, N = setup.medium, dr.width(t0)
    ray, t, start, h = midpoints(t0, t1, steps)
    w = dr.gather(mi.Vector3f, rays.direction, ray)
    x = vec3(setup.camera.origin, mi.Point3f) + t * w
    out = np.zeros((N, 3))
    for light in setup.lights:
        a = dr.zeros(mi.Vector3f, dr.width(t)) + vec3(light.axis)
        lit = ~setup.scene.ray_test(mi.Ray3f(x, a))
        path = sun_path(setup.volume, x, light.axis)
        rho = phase_hg(dr.dot(w, a), med.g)
        for c in range(3):
            v = dr.select(lit, rho * dr.exp(-float(med.sigma_t[c]) * (t - start + path)) * h, 0.0)
            out[:, c] += (np.asarray(dr.block_reduce(dr.ReduceOp.Add, v, steps))
                          * med.sigma_s[c] * light.intensity[c])
    return out.reshape(setup.camera.height, setup.camera.width, 3)


def relmse(ref, test):
    return float(np.mean((test - ref) ** 2 / (ref ** 2 + 1e-2 * np.mean(ref) ** 2)))


@pytest.mark.parametrize("volume", ["cube", "sphere"])
def test_antiderivative_matches_quadrature(volume):
    """``H(t)`` at random points of random segments against 20000 midpoints of the exact
    integrand (l from ``ray_interval`` at each). A cube: nodes at the kinks of l
    (``SunPath.exact``), within 2e-5 (float32). A sphere: with 16 nodes within 5e-3; with 8,
    within twice ``SunPath.error`` (the estimate that ``sun_path`` refines by)."""
    setup = load(sun_scene(volume))
    rng = np.random.default_rng(1)
    n = 64
    w = rng.normal(size=(n, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    wv = mi.Vector3f(*(mi.Float(w[:, i].astype(np.float32)) for i in range(3)))
    C = setup.camera.origin
    seg = ray_interval(setup.volume, C, wv, 0.0, dr.inf)
    t0, t1 = seg.t_in, seg.t_out
    a = -np.asarray(SUN) / np.linalg.norm(SUN)
    f = np.append(rng.uniform(0, 1, n - 1), 1.0)
    tq = t0 + mi.Float(f.astype(np.float32)) * (t1 - t0)
    ray, t, start, h = midpoints(t0, tq, 20000)
    x = vec3(C, mi.Point3f) + t * dr.gather(mi.Vector3f, wv, ray)
    l = sun_path(setup.volume, x, a)
    ref = np.array([np.asarray(dr.block_reduce(
        dr.ReduceOp.Add, dr.exp(-float(sig) * (t - start + l)) * h, 20000))
        for sig in setup.medium.sigma_t])
    fine = SunPath(setup.volume, setup.medium.sigma_t, a, C, wv, t0, t1, 16)
    assert fine.exact == (volume == "cube")
    if fine.exact:
        np.testing.assert_allclose(np.array(fine.at(tq)), ref, rtol=2e-5, atol=1e-7)
        assert not np.any(np.asarray(fine.error))
        return
    # linear l between nodes: most off on a sphere where the sun ray grazes it (l ~ sqrt
    # there); 5e-3 is a third of the per-pixel rms error that relMSE 2e-4 allows
    np.testing.assert_allclose(np.array(fine.at(tq)), ref, rtol=5e-3, atol=1e-6)
    coarse = SunPath(setup.volume, setup.medium.sigma_t, a, C, wv, t0, tq, 8)
    actual = np.abs(np.array(coarse.at(tq))[0] / ref[0] - 1)
    assert np.all(actual <= 2 * np.asarray(coarse.error) + 1e-4), (actual, coarse.error)
    assert actual.max() > 1e-3                      # 8 nodes are visibly coarser


def test_lit_test_matches_shadow_rays():
    """``beta < B(s_j)`` of the rectified map against a shadow ray towards the sun from the
    point at axial position p on the sun ray (slice i, sample j), for random i, j, p."""
    setup = load(sun_scene())
    frame = sun_frame(setup.camera.origin, setup.lights[0].axis)
    slices = screen_slices(frame, setup.camera, setup.scene.sensors()[0], 64)
    n, ds = 256, 0.05
    rect = rectify_sun(setup.scene, frame, slices, n, ds)
    B = np.asarray(rect.B).reshape(slices.count, n)
    rng = np.random.default_rng(2)
    i, j = rng.integers(0, slices.count, 4000), rng.integers(0, n, 4000)
    p = rng.uniform(-6, top(setup.scene, frame), 4000)
    s = (j + 0.5) * ds
    al = slices.alphas[i]
    e = np.cos(al)[:, None] * frame.e1 + np.sin(al)[:, None] * frame.e2
    x = frame.C + s[:, None] * e + p[:, None] * frame.a
    xv = mi.Point3f(*(mi.Float(x[:, k].astype(np.float32)) for k in range(3)))
    lit = ~np.asarray(setup.scene.ray_test(mi.Ray3f(xv, dr.zeros(mi.Vector3f, 4000)
                                                    + vec3(frame.a))))
    predicted = np.arctan2(s, p) < B[i, j]
    near = np.abs(np.arctan2(s, p) - np.where(np.isfinite(B[i, j]), B[i, j], 9)) < 1e-4
    assert np.mean(lit) > 0.3 and np.mean(~lit) > 0.05          # both kinds occur
    assert np.array_equal(predicted[~near], lit[~near])


def test_adaptive_rectification_matches_tracing_every_ray():
    """``rectify_sun`` with ``step`` 4 and 16 (every step-th sun ray traced, chords on planar
    primitives, the other intervals split) against every sun ray traced: the same ``B`` (the
    posts and the roof are planar: chords are exact to float32), with fewer rays traced;
    likewise with an ``s_limit`` per slice."""
    setup = load(sun_scene())
    frame = sun_frame(setup.camera.origin, setup.lights[0].axis)
    slices = screen_slices(frame, setup.camera, setup.scene.sensors()[0], 64)
    n, ds = 256, 0.05
    limit = mi.Float(np.linspace(3.0, 14.0, slices.count).astype(np.float32))
    for s_limit in (None, limit):
        every = rectify_sun(setup.scene, frame, slices, n, ds, s_limit)
        ref = np.asarray(every.B)
        assert np.isinf(ref).mean() > 0.1 and np.isfinite(ref).mean() > 0.1   # both occur
        for step in (4, 16):
            rect = rectify_sun(setup.scene, frame, slices, n, ds, s_limit, step)
            B = np.asarray(rect.B)
            assert np.array_equal(np.isinf(B), np.isinf(ref))
            np.testing.assert_allclose(B[np.isfinite(B)], ref[np.isfinite(ref)], rtol=1e-5,
                                       atol=1e-6)
            assert rect.traced < 0.6 * every.traced


@pytest.mark.parametrize("case", [
    dict(),                                            # camera inside a fog box, sun ahead
    dict(volume="sphere"),
    dict(inside=False, origin=(0, 1.5, 11)),           # camera outside the box
    dict(sun=[-0.35, -0.5, -1.0], g=-0.4),             # sun behind the camera
    dict(sun=[0.0, -0.3, 1.0], target=(0, 1.9, 0), g=0.7),   # sun near the view axis
])
def test_render_matches_march(case):
    """The whole in-scatter of ``render`` against ``march`` (1024 midpoints a ray)."""
    d = sun_scene(**case)
    setup = load(d)
    ref = march(setup)
    r = epi_scatter.render(mi.load_dict(d, optimize=False))
    assert ref.max() > 0
    assert relmse(ref, r.inscatter) < 1e-4, relmse(ref, r.inscatter)
    assert abs(r.inscatter.mean() / ref.mean() - 1) < 3e-3


def test_no_occluder_is_closed_form():
    """Fog and sun without a shape but the volume: no map, H(t1) per ray."""
    d = sun_scene()
    for k in ("floor", "post1", "post2", "roof"):
        del d[k]
    setup = load(d)
    r = epi_scatter.render(mi.load_dict(d, optimize=False))
    assert "rectify" in r.skipped
    assert relmse(march(setup, 256), r.inscatter) < 1e-6


def test_zero_irradiance_is_skipped():
    d = sun_scene()
    d["sun"]["irradiance"]["value"] = [0.0, 0.0, 0.0]
    r = epi_scatter.render(mi.load_dict(d, optimize=False))
    assert "zero intensity" in r.skipped["light"] and r.inscatter.max() == 0


def test_resample_mode_matches_march():
    """rectification='resample': B from the orthographic sun map (nearest texel); the map is
    a stage and the frame cache reuses it for a second frame."""
    from epi_scatter.pipeline import FrameCache
    d = sun_scene()
    setup = load(d)
    ref = march(setup)
    cache = FrameCache()
    r = epi_scatter.render(setup, Settings(rectification="resample"), cache)
    assert r.stages["shadow_map"].shape == (1, 1024, 1024)
    assert relmse(ref, r.inscatter) < 1e-4, relmse(ref, r.inscatter)
    again = epi_scatter.render(setup, Settings(rectification="resample"), cache)
    assert "reused" in again.skipped["shadow_map"]
    np.testing.assert_array_equal(again.inscatter, r.inscatter)


def test_stage_dump_and_report_figures(tmp_path):
    """The sun's pass has a rectified map and trees but no tables: the stage dump and the
    report's stage figures show what it has (a KeyError 'lowrank_A' before)."""
    from epi_scatter.dump import dump_stages
    from validation.report import stage_images
    r = epi_scatter.render(mi.load_dict(sun_scene(res=16), optimize=False))
    files = dump_stages(r, str(tmp_path / "stages"))
    assert "rectified.exr" in files and not any("lowrank" in f for f in files)
    figures = stage_images(str(tmp_path), "sun", r, np.zeros((16, 16, 3), np.uint8))
    assert {"rectified", "minmax", "intervals"} <= figures.keys() and "tables" not in figures


def test_settings_reach_the_sun_pass():
    """``traversal="scan"`` walks the leaves (the trees' roots are not built: the tree walk
    would read garbage) and gives the tree's image; ``resolve_edges=False`` blends the edges
    (no own-ray tracing); ``validate`` marks the rays on corrupt slices (none here)."""
    d = sun_scene()
    setup = load(d)
    tree = epi_scatter.render(setup)
    scan = epi_scatter.render(setup, Settings(traversal="scan"))
    np.testing.assert_allclose(scan.inscatter, tree.inscatter, rtol=1e-4, atol=1e-7)
    assert scan.stages["iterations"].max() > tree.stages["iterations"].max()
    blend = epi_scatter.render(setup, Settings(resolve_edges=False))
    ref = march(setup)
    assert relmse(ref, tree.inscatter) < relmse(ref, blend.inscatter)
    assert not tree.stages["corrupt"].any() and "corrupt stage data" not in tree.warnings


def test_result_freed_without_the_cycle_collector():
    """The sun's pass leaves no reference cycle: a dropped Result frees its stage arrays at
    once (a cycle held every frame's arrays until Python's cycle collector ran, so that each
    new frame allocated fresh memory). The slices are the frame cache's (reused by the next
    frame of the same view, as the point lights' are)."""
    import gc
    import weakref
    setup = load(sun_scene())
    gc.collect()
    gc.disable()
    try:
        r = epi_scatter.render(setup, Settings())
        kept = [weakref.ref(r.parts[k]) for k in ("rectified", "minmax")]
        slices = weakref.ref(r.parts["slices"])
        del r
        assert [k() for k in kept] == [None] * 2
        assert epi_scatter.render(setup, Settings()).parts["slices"] is slices()
    finally:
        gc.enable()


def test_rays_outside_the_fog_are_not_integrated(monkeypatch):
    """Camera outside the fog box, far enough that many rays miss it: the pass integrates the
    rays that meet the fog only (``FOGLESS_SHARE``) and gives the image and per-ray figures of
    integrating every ray; the rays that miss it are not walked (0 iterations, not the root's
    1)."""
    import epi_scatter.sun_pass as sp
    setup = load(sun_scene(inside=False, origin=(0, 2.5, 24), target=(0, 2.0, 0)))
    got = epi_scatter.render(setup)
    t0, t1 = (got.stages[k] for k in ("gamma_min", "gamma_max"))
    fogless = ~(t1 > t0)
    assert sp.FOGLESS_SHARE <= fogless.mean() < 0.9
    monkeypatch.setattr(sp, "FOGLESS_SHARE", 2.0)           # never compacted
    every = epi_scatter.render(setup)
    np.testing.assert_allclose(got.inscatter, every.inscatter, rtol=1e-6, atol=1e-9)
    for k in ("intervals", "iterations", "unfinished"):       # not walked: none
        np.testing.assert_array_equal(got.stages[k][~fogless], every.stages[k][~fogless])
        assert not got.stages[k][fogless].any()
    assert got.inscatter[fogless].max() == 0


def test_short_segments_match_a_loop():
    """``_short`` (one launch, the telescoped sum) against its loop: per part, the shadow ray
    from the part's centre and ``H`` at both ends."""
    import epi_scatter.sun_pass as sp
    setup = load(sun_scene())
    rays = trace_camera(setup)
    t0, t1 = _fog(setup, rays.direction, rays.start, rays.depth)
    frame = sun_frame(setup.camera.origin, setup.lights[0].axis)
    path = SunPath(setup.volume, setup.medium.sigma_t, frame.a, frame.C, rays.direction, t0, t1)
    ta, tb = t0 + (t1 - t0) * 0.5, t0 + (t1 - t0) * 0.7     # segments inside the path's
    ray = dr.arange(mi.UInt32, dr.width(t0))
    got = np.array([np.asarray(v) for v in sp._short(setup.scene, frame, path, ray,
                                                      rays.direction, ta, tb)])
    a = dr.zeros(mi.Vector3f, dr.width(t0)) + vec3(frame.a)
    step = (tb - ta) / sp.SHORT_STEPS
    want = np.zeros_like(got)
    for j in range(sp.SHORT_STEPS):
        x = vec3(frame.C, mi.Point3f) + (ta + (j + 0.5) * step) * rays.direction
        lit = np.asarray(~setup.scene.ray_test(mi.Ray3f(x, a)))
        lo, hi = path.at(ta + j * step), path.at(ta + (j + 1) * step)
        want += lit * np.array([np.asarray(h) - np.asarray(l) for l, h in zip(lo, hi)])
    whole = np.array([np.asarray(h) - np.asarray(l) for l, h in zip(path.at(ta), path.at(tb))])
    assert (want > 0.99 * whole).any() and (want < 0.01 * whole).any()   # lit, shadowed
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6 * want.max())


def test_chord_step_scales_with_the_samples():
    """``chord_step``: ``rectify_step`` at CHORD_SAMPLES sun rays a slice, proportionally less
    below (traced rays never further apart than at the defaults), never above it."""
    from epi_scatter.sun_pass import CHORD_SAMPLES, chord_step
    assert chord_step(4, CHORD_SAMPLES) == 4 and chord_step(4, 4 * CHORD_SAMPLES) == 4
    assert chord_step(4, CHORD_SAMPLES // 2) == 2 and chord_step(4, CHORD_SAMPLES // 8) == 1
    assert chord_step(1, CHORD_SAMPLES) == 1 and chord_step(8, 4) == 1
