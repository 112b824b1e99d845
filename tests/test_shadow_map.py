"""epi_scatter.shadow_map: cube map (point) and frustum (spot) distances against direct tracing
and an analytic sphere, and ``lookup`` against a numpy face/texel selection."""
import math
import subprocess
import sys
from pathlib import Path

import epi_scatter  # noqa: F401  (selects LLVM before drjit/mitsuba)
import mitsuba as mi
import numpy as np
import pytest

from conftest import (camera_dict, floor_dict, point_light, scene_dict, setup_of, sphere_dict,
                      spot_light, to_np, to_vec3, trace_numpy_rays)
from epi_scatter.shadow_map import (MAX_SPOT_FACE_ANGLE, light_faces, render_shadow_map,
                                    trace_distance)

LIGHT = np.array([0.2, 1.0, 0.1])
BIG_C, BIG_R = np.array([0.0, 0.5, 0.0]), 4.0


def _scene(light=None, enclosing_only=False):
    light = light or point_light(LIGHT)
    shapes = {"big": sphere_dict(BIG_C, BIG_R)}
    if not enclosing_only:
        shapes.update(floor=floor_dict(2.0), ball=sphere_dict((0.8, 0.6, 0.5), 0.3))
    return setup_of(scene_dict(camera_dict((0, 1, 3.5), (0, 0.5, 0), width=8, height=8),
                               light, **shapes))


def texel_directions(faces, tan_half, res):
    """Brute force: unit directions of every texel ``[face, j, i]`` (module docstring)."""
    c = (2 * (np.arange(res) + 0.5) / res - 1) * tan_half
    x, y = np.meshgrid(c, c)                                   # [j, i]
    d = (faces[:, None, None, 2, :] + x[None, :, :, None] * faces[:, None, None, 0, :]
         + y[None, :, :, None] * faces[:, None, None, 1, :]).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def brute_lookup_index(faces, tan_half, res, d):
    """Brute force: flat texel index of directions d (-1: outside every face)."""
    if len(faces) == 1:
        face = np.zeros(len(d), int)
    else:
        ax = np.argmax(np.abs(d), axis=1)
        face = 2 * ax + (d[np.arange(len(d)), ax] < 0)
    F = faces[face]
    fwd = np.sum(d * F[:, 2], axis=1)
    x = np.sum(d * F[:, 0], axis=1) / (fwd * tan_half)
    y = np.sum(d * F[:, 1], axis=1) / (fwd * tan_half)
    inside = (fwd > 0) & (np.abs(x) <= 1) & (np.abs(y) <= 1)
    i = np.clip(np.floor((x + 1) / 2 * res).astype(int), 0, res - 1)
    j = np.clip(np.floor((y + 1) / 2 * res).astype(int), 0, res - 1)
    return np.where(inside, (face * res + j) * res + i, -1), x, y


def test_cube_faces_are_right_handed_frames_in_order():
    faces, tan_half = light_faces(_scene().light)
    assert faces.shape == (6, 3, 3) and tan_half == 1.0
    for k, F in enumerate(faces):
        np.testing.assert_allclose(F @ F.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(np.cross(F[0], F[1]), F[2], atol=1e-12)
        expect = np.zeros(3)
        expect[k // 2] = 1.0 if k % 2 == 0 else -1.0           # +x -x +y -y +z -z
        np.testing.assert_allclose(F[2], expect)


def test_cube_map_enclosing_sphere_analytic():
    """Light inside a sphere: every texel's distance is the analytic exit distance."""
    setup = _scene(enclosing_only=True)
    res = 16
    sm = render_shadow_map(setup.scene, setup.light, res)
    d = texel_directions(sm.faces, sm.tan_half, res)
    oc = LIGHT - BIG_C
    b = d @ oc
    t = -b + np.sqrt(b * b - (oc @ oc - BIG_R ** 2))
    got = to_np(sm.distance)
    assert got.shape == (6 * res * res,)
    np.testing.assert_allclose(got, t, rtol=3e-5)


def test_cube_map_vs_direct_tracing():
    setup = _scene()
    res = 24
    sm = render_shadow_map(setup.scene, setup.light, res)
    d = texel_directions(sm.faces, sm.tan_half, res)
    ref = trace_numpy_rays(setup.scene, LIGHT, d)
    got = to_np(sm.distance)
    close = np.isclose(got, ref, rtol=1e-4)
    # only silhouette texels may differ (float32 directions); measured: all agree
    assert close.mean() >= 0.995, f"{(~close).sum()} texels differ"
    assert np.unique(np.round(got, 2)).size > 50                # not a constant map


def test_lookup_returns_texel_of_direction(rng):
    setup = _scene()
    res = 8
    sm = render_shadow_map(setup.scene, setup.light, res)
    ids = np.arange(6 * res * res, dtype=np.float32)
    sm.distance = mi.Float(ids)                                  # each texel holds its index
    # texel centres map to themselves
    d = texel_directions(sm.faces, sm.tan_half, res)
    assert np.array_equal(to_np(sm.lookup(to_vec3(d))), ids)
    # random directions, away from texel edges (float32 floor)
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    idx, x, y = brute_lookup_index(sm.faces, sm.tan_half, res, d)
    frac = lambda z: np.abs((z + 1) / 2 * res - np.round((z + 1) / 2 * res))  # noqa: E731
    srt = np.sort(np.abs(d), axis=1)
    ok = (frac(x) > 1e-4) & (frac(y) > 1e-4) & (srt[:, 2] - srt[:, 1] > 1e-5)
    assert np.all(idx >= 0)
    got = to_np(sm.lookup(to_vec3(d)))
    assert np.array_equal(got[ok], idx[ok].astype(np.float64))
    assert ok.mean() > 0.99


@pytest.mark.parametrize("cutoff", [20.0, 40.0])
def test_spot_frustum_distance_and_lookup(cutoff, rng):
    L = np.array([0.0, 3.0, 0.5])
    spot = spot_light(L, (0.3, 0.0, 0.0), cutoff=cutoff, beam=cutoff / 2)
    setup = setup_of(scene_dict(camera_dict((0, 1, 3.5), (0, 0.5, 0), width=8, height=8), spot,
                                floor=floor_dict(1.0), ball=sphere_dict((0.2, 1.0, 0.3), 0.4)))
    res = 32
    sm = render_shadow_map(setup.scene, setup.light, res)
    assert len(sm.faces) == 1
    assert sm.tan_half == pytest.approx(math.tan(math.radians(cutoff)), rel=1e-3)
    np.testing.assert_allclose(sm.faces[0, 2], setup.light.axis, atol=1e-6)
    d = texel_directions(sm.faces, sm.tan_half, res)
    ref = trace_numpy_rays(setup.scene, L, d)
    got = to_np(sm.distance)
    assert np.isclose(got, ref, rtol=1e-4).mean() >= 0.995
    assert np.any(np.isinf(got)) and np.any(np.isfinite(got))  # the floor ends inside the cone
    # every direction of the cone is inside the frustum; behind the light: inf
    cone = setup.light.axis + 0.2 * rng.normal(size=(5000, 3))
    cone /= np.linalg.norm(cone, axis=1, keepdims=True)
    inside = cone @ setup.light.axis > math.cos(setup.light.cutoff)
    idx, *_ = brute_lookup_index(sm.faces, sm.tan_half, res, cone)
    assert np.all(idx[inside] >= 0)
    sm.distance = mi.Float(np.arange(res * res, dtype=np.float32))
    look = to_np(sm.lookup(to_vec3(cone)))
    assert np.array_equal(look[idx >= 0], idx[idx >= 0].astype(np.float64))
    assert np.all(np.isinf(look[idx < 0]))
    assert np.all(np.isinf(to_np(sm.lookup(to_vec3(-cone)))))


def test_wide_spot_uses_cube_map():
    spot = spot_light((0, 3, 0), (0, 0, 0), cutoff=80.0, beam=60.0)
    setup = setup_of(scene_dict(camera_dict((0, 1, 3.5), (0, 0.5, 0), width=8, height=8), spot,
                                floor=floor_dict(2.0)))
    assert setup.light.cutoff > MAX_SPOT_FACE_ANGLE
    faces, tan_half = light_faces(setup.light)
    assert len(faces) == 6 and tan_half == 1.0


def test_trace_distance_inf_without_hit():
    setup = _scene()
    d = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    r = to_np(trace_distance(setup.scene, LIGHT + [0, 0, 0], to_vec3(d)))
    assert r[0] == pytest.approx(1.0, rel=1e-5)                  # the floor at y = 0
    empty = setup_of(scene_dict(camera_dict((0, 1, 3.5), (0, 0.5, 0), width=4, height=4),
                                point_light(LIGHT)))
    assert np.all(np.isinf(to_np(trace_distance(empty.scene, LIGHT, to_vec3(d)))))


LIFETIME_SCRIPT = """
import sys, gc
sys.path.insert(0, {tests!r})
import conftest as c
import numpy as np
from epi_scatter.shadow_map import render_shadow_map
setup = c.setup_of(c.scene_dict(c.camera_dict((0, 1.5, 4), (0.2, 0.4, 0), width=8, height=8),
                                c.point_light((1.5, 3, 1)), floor=c.floor_dict(),
                                ball=c.sphere_dict((0.3, 0.6, 0), 0.5)))
sm = render_shadow_map(setup.scene, setup.light, 16)
del setup
gc.collect()
print(float(np.array(sm.distance)[0]))
"""


def test_shadow_map_outlives_the_scene():
    code = LIFETIME_SCRIPT.format(tests=str(Path(__file__).resolve().parent))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, f"exit {proc.returncode}: {proc.stderr[-500:]}"
