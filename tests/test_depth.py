"""epi_scatter.depth: camera rays, depth and the attenuated surface term, against numpy ray /
plane / sphere intersection and the hand formula
``rho/pi * cos * I w / d^2 * exp(-sigma_t (t_s + d))`` (shadowed where the sphere blocks)."""
import math
import subprocess
import sys
from pathlib import Path

import epi_scatter  # noqa: F401  (selects LLVM before drjit/mitsuba)
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from conftest import (camera_dict, camera_directions, camera_local_directions, film_grid,
                      floor_dict, point_light, scene_dict, setup_of, sphere_dict, spot_light,
                      to_np)
from epi_scatter.depth import (edge_pixels, fine_offsets, nonplanar_pixels, per_ray,
                               pixel_samples, pixels, refine_cells, surface_pixels,
                               trace_camera)

WIDTH, HEIGHT = 32, 24
HALF = 3.0                                  # floor |x|, |z| <= HALF at y = 0
SPHERE_C, SPHERE_R = np.array([0.3, 0.6, 0.0]), 0.5
R_FLOOR, R_SPHERE = 0.6, 0.4
SIGMA_T = 0.1
NEAR = 0.01


def _scene(light="point", medium=True, near_clip=NEAR):
    cam = camera_dict((0.0, 1.5, 4.0), (0.2, 0.4, 0.0), fov=55, width=WIDTH, height=HEIGHT,
                      medium=medium, sigma_t=SIGMA_T, near_clip=near_clip)
    if light == "point":
        em = point_light((1.5, 3.0, 1.0), 10.0)
    else:
        em = spot_light((1.5, 3.0, 1.0), (0.0, 0.0, -0.3), 40.0, cutoff=35.0, beam=20.0)
    return setup_of(scene_dict(cam, em, floor=floor_dict(HALF, r=R_FLOOR),
                               ball=sphere_dict(SPHERE_C, SPHERE_R, r=R_SPHERE)))


def _sphere_hit(o, d, c, r):
    """First t >= 0 of rays o + t d (unit d) on the sphere, inf; and the robustness margin."""
    oc = o - c
    b = np.sum(d * oc, axis=-1)
    disc = b * b - (np.sum(oc * oc, axis=-1) - r * r)
    sq = np.sqrt(np.maximum(disc, 0.0))
    t = np.where(disc > 0, -b - sq, np.inf)
    t = np.where(t > 0, t, np.inf)
    return t, np.abs(disc)


def brute_force(setup, u=None, v=None):
    """numpy depth (from the camera), surface radiance (N, 3) and a per-ray 'robust' mask
    (away from silhouettes, the floor's edge and shadow boundaries) of the rays through film
    positions (u, v) (default: the pixel centres)."""
    cam, light = setup.camera, setup.light
    u, v = film_grid(WIDTH, HEIGHT) if u is None else (u, v)
    d = camera_directions(cam, u, v)
    dz = camera_local_directions(cam, u, v)[:, 2]
    C = cam.origin
    start = NEAR / dz
    # floor y = 0
    with np.errstate(divide="ignore", invalid="ignore"):
        tf = np.where(d[:, 1] < 0, -C[1] / d[:, 1], np.inf)
    pf = C + np.where(np.isfinite(tf), tf, 0)[:, None] * d
    edge = HALF - np.maximum(np.abs(pf[:, 0]), np.abs(pf[:, 2]))
    tf = np.where((edge >= 0) & (tf > start), tf, np.inf)
    ts, disc = _sphere_hit(C, d, SPHERE_C, SPHERE_R)
    on_sphere = ts < tf
    t = np.minimum(tf, ts)
    hit = np.isfinite(t)
    depth = np.where(hit, t, 1e4 / dz)           # far clip: the plane z_local = 1e4
    robust = (np.abs(edge) > 2e-3) | ~np.isfinite(tf) | on_sphere
    robust &= disc > 1e-3
    # surface term
    p = C + np.where(hit, t, 0)[:, None] * d
    n = np.where(on_sphere[:, None], (p - SPHERE_C) / SPHERE_R, [0.0, 1.0, 0.0])
    to_l = light.position - p
    dist = np.linalg.norm(to_l, axis=1)
    wl = to_l / dist[:, None]
    cos = np.maximum(np.sum(n * wl, axis=1), 0.0)
    robust &= (cos > 1e-3) | (np.sum(n * wl, axis=1) < -1e-3) | ~hit
    # shadow: the floor only, by the sphere (distance of the segment to the centre vs R)
    s = np.clip(np.sum((SPHERE_C - p) * wl, axis=1), 0, dist)
    gap = np.linalg.norm(p + s[:, None] * wl - SPHERE_C, axis=1) - SPHERE_R
    shadow = ~on_sphere & (gap < 0)
    robust &= on_sphere | (np.abs(gap) > 2e-3) | ~hit
    refl = np.where(on_sphere, R_SPHERE, R_FLOOR)
    w = light.falloff(-wl @ light.axis) if light.kind == "spot" else 1.0
    sig = SIGMA_T if setup.medium is not None else 0.0
    L = refl / math.pi * cos * w * light.intensity[0] / dist ** 2 * np.exp(-sig * (np.where(hit, t, 0) - start + dist))
    L = np.where(hit & ~shadow, L, 0.0)
    return d, start, depth, np.repeat(L[:, None], 3, axis=1), robust, hit, shadow


def test_pixel_samples_match_film_grid():
    for n in (1, 2, 3):
        p = to_np(pixel_samples(5, 3, n))
        u, v = film_grid(5, 3, n)
        np.testing.assert_allclose(p, np.stack([u, v], 1), atol=1e-7)


def test_pixels_average_each_pixels_subpixel_rays():
    """``per_ray`` and ``pixels`` read the rays in ``pixel_samples``' order: pixel-major, the
    n x n subpixel rays of pixel (y, x) at ``(y W + x) n^2 + k``; against a loop over them."""
    class Cam:
        width, height = 5, 3
    for n in (1, 2, 3):
        rng = np.random.default_rng(n)
        v = rng.random((Cam.height * Cam.width * n * n, 3)).astype(np.float32)
        colour = mi.Color3f(*(mi.Float(v[:, c]) for c in range(3)))
        want = np.zeros((Cam.height, Cam.width, 3))
        for y in range(Cam.height):
            for x in range(Cam.width):
                want[y, x] = v[(y * Cam.width + x) * n * n:(y * Cam.width + x + 1) * n * n].mean(0)
        got = pixels(colour, Cam, n)
        assert got.dtype == np.float32 and got.shape == (Cam.height, Cam.width, 3)
        np.testing.assert_allclose(got, want, rtol=1e-6)
        rays = per_ray(mi.Float(v[:, 0]), Cam, n)
        assert rays.shape == ((Cam.height, Cam.width) if n == 1 else (Cam.height, Cam.width, n * n))
        np.testing.assert_array_equal(rays.reshape(-1), v[:, 0])


def test_camera_rays_direction_and_start():
    setup = _scene()
    rays = trace_camera(setup)
    d, start, *_ = brute_force(setup)
    assert (rays.width, rays.height, rays.subpixels) == (WIDTH, HEIGHT, 1)
    np.testing.assert_allclose(to_np(rays.direction), d, atol=1e-6)
    np.testing.assert_allclose(to_np(rays.start), start, atol=1e-6)   # float32 |o - C|


@pytest.mark.parametrize("light", ["point", "spot"])
@pytest.mark.parametrize("medium", [True, False])
def test_depth_and_surface_vs_brute_force(light, medium):
    setup = _scene(light, medium)
    rays = trace_camera(setup)
    _, _, depth, L, robust, hit, shadow = brute_force(setup)
    # the scene must exercise every case: sky, floor lit, floor in shadow, sphere
    assert hit.sum() > 100 and (~hit).sum() > 20 and shadow.sum() > 5
    assert robust.mean() > 0.95
    got_depth = to_np(rays.depth)
    np.testing.assert_allclose(got_depth[robust], depth[robust], rtol=2e-5)
    got = to_np(rays.surface)
    assert got.shape == (WIDTH * HEIGHT, 3)
    np.testing.assert_allclose(got[robust], L[robust], rtol=2e-4, atol=1e-7)
    assert np.all(np.isfinite(got)) and np.all(got >= 0)


def test_near_clip_measured_from_camera():
    """Depth is the distance from the camera position, not from the near-clip origin; the
    camera-side attenuation runs from the ray origin (as volpath's)."""
    sa_, sb_ = _scene(), _scene(near_clip=0.5)       # keep the scenes alive (see below)
    a, b = trace_camera(sa_), trace_camera(sb_)
    da, db = to_np(a.depth), to_np(b.depth)
    hit = da < 1e3
    np.testing.assert_allclose(da[hit], db[hit], rtol=2e-5)
    ratio = to_np(b.surface)[:, 0] / np.maximum(to_np(a.surface)[:, 0], 1e-30)
    lit = to_np(a.surface)[:, 0] > 1e-4
    sb, sa = to_np(b.start), to_np(a.start)
    np.testing.assert_allclose(ratio[lit], np.exp(SIGMA_T * (sb - sa))[lit], rtol=1e-4)


def test_subpixel_rays():
    setup = _scene()
    rays = trace_camera(setup, subpixels=2)
    assert rays.subpixels == 2 and dr.width(rays.depth) == WIDTH * HEIGHT * 4
    u, v = film_grid(WIDTH, HEIGHT, 2)
    np.testing.assert_allclose(to_np(rays.direction), camera_directions(setup.camera, u, v),
                               atol=1e-6)


def test_surface_sums_every_light():
    """Two lights: the surface term is the sum of each light's (``trace_camera(lights=...)``),
    and each light's is the one-light brute force."""
    one = _scene()
    spot = _scene("spot")
    both = setup_of(scene_dict(camera_dict(
        (0.0, 1.5, 4.0), (0.2, 0.4, 0.0), fov=55, width=WIDTH, height=HEIGHT,
        sigma_t=SIGMA_T, near_clip=NEAR), point_light((1.5, 3.0, 1.0), 10.0),
        lamp=spot_light((1.5, 3.0, 1.0), (0.0, 0.0, -0.3), 40.0, cutoff=35.0, beam=20.0),
        floor=floor_dict(HALF, r=R_FLOOR), ball=sphere_dict(SPHERE_C, SPHERE_R, r=R_SPHERE)))
    total = to_np(trace_camera(both).surface)
    parts = [to_np(trace_camera(both, lights=[lt]).surface) for lt in both.lights]
    np.testing.assert_allclose(total, parts[0] + parts[1], rtol=1e-5, atol=1e-7)
    for setup, part in ((one, parts[0]), (spot, parts[1])):
        *_, L, robust, _, _ = brute_force(setup)
        np.testing.assert_allclose(part[robust], L[robust], rtol=2e-4, atol=1e-7)


LIFETIME_SCRIPT = """
import sys, gc
sys.path.insert(0, {tests!r})
import conftest as c
import numpy as np
from epi_scatter.depth import trace_camera
rays = trace_camera(c.setup_of(c.scene_dict(
    c.camera_dict((0, 1.5, 4), (0.2, 0.4, 0), width=8, height=8), c.point_light((1.5, 3, 1)),
    floor=c.floor_dict(), ball=c.sphere_dict((0.3, 0.6, 0), 0.5))))
gc.collect()
print(float(np.array(rays.surface).sum()), float(np.array(rays.depth).sum()))
"""


def test_camera_rays_outlive_the_scene():
    code = LIFETIME_SCRIPT.format(tests=str(Path(__file__).resolve().parent))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, f"exit {proc.returncode}: {proc.stderr[-500:]}"


def _fine_film(py, px, n, m, latin):
    """Film positions (u, v) of ``fine_offsets(n, m, latin)`` in the pixels (py, px),
    pixel-major."""
    off = fine_offsets(n, m, latin)
    return ((px[:, None] + off[None, :, 0]).ravel() / WIDTH,
            (py[:, None] + off[None, :, 1]).ravel() / HEIGHT)


@pytest.mark.parametrize("n, m, K", [(2, 4, 89), (4, 4, 377), (3, 2, 55), (2, 1, 5)])
def test_fine_offsets_grid_and_lattice(n, m, K):
    """The grid: m^2 points per sub-pixel cell, listed cell by cell, the centres of its m x m
    grid. The lattice: K points, the least Fibonacci number >= n^2 m^2, projecting onto the K
    midpoints (i + 1/2) / K of both axes, spread nearly as a square grid of K points (on the
    torus no two closer than 0.9 / sqrt(K); measured 0.93 - 1.0)."""
    cell, k = np.divmod(np.arange(n * n * m * m), m * m)
    square = np.stack([cell % n * m + k % m, cell // n * m + k // m], axis=1)
    np.testing.assert_allclose(fine_offsets(n, m), (square + 0.5) / (n * m), atol=1e-12)
    latin = fine_offsets(n, m, latin=True)
    assert latin.shape == (K, 2)
    for axis in (0, 1):
        np.testing.assert_allclose(np.sort(latin[:, axis]), (np.arange(K) + 0.5) / K, atol=1e-12)
    d = latin[:, None] - latin[None]
    d -= np.round(d)                                   # on the torus
    dist = np.hypot(d[..., 0], d[..., 1]) + np.eye(K)
    assert dist.min() >= 0.9 / math.sqrt(K)


def test_refine_cells_averages_the_fine_points():
    """``refine_cells`` replaces the picked pixels' cells by the means of ``fine_values`` at
    ``fine_offsets``, on the grid (each cell its own) and latin (every cell the pixel's): here
    a colour that is a smooth function of the ray direction, against numpy at those film
    positions; every other pixel keeps its values."""
    setup = _scene()
    n, m = 2, 3
    coarse = trace_camera(setup, n)
    before = to_np(coarse.surface).reshape(HEIGHT, WIDTH, n * n, 3)
    py, px = np.array([0, 5, 23]), np.array([7, 0, 31])
    f = lambda d: np.stack([d[:, 0] ** 2, 1 + d[:, 1], np.exp(d[:, 2])], axis=1)
    keep = np.ones((HEIGHT, WIDTH), bool)
    keep[py, px] = False
    for latin, cells in ((False, n * n), (True, 1)):
        got, count = refine_cells(
            setup, coarse.surface, n, m, lambda s: (py, px),
            lambda ray: mi.Color3f(*(lambda d: (d.x ** 2, 1 + d.y, dr.exp(d.z)))(ray.d)),
            latin=latin)
        assert count == 3
        got = to_np(got).reshape(HEIGHT, WIDTH, n * n, 3)
        want = f(camera_directions(setup.camera, *_fine_film(py, px, n, m, latin)))
        want = want.reshape(3, cells, -1, 3).mean(axis=2)
        np.testing.assert_allclose(got[py, px], np.broadcast_to(want, (3, n * n, 3)), rtol=2e-6)
        np.testing.assert_array_equal(got[keep], before[keep])


def test_surface_refinement_at_edges():
    """2 x 2 sub-pixels refined with m = 4: the ``surface_pixels`` hold the mean of the brute
    force at the 89 points of their Fibonacci lattice (``fine_offsets``, latin), the others
    keep their 2 x 2 mean; against a 16 x 16 grid per pixel (numpy) the summed error falls to
    under 20 % of the unrefined one's (measured: 11.3 %; the 8 x 8 grid in the same pixels:
    11.5 %, the rest is the 16 x 16 grid's own error at the sphere's and the shadow's curved
    edges) and no unrefined pixel is off by more than the refinement tolerance. The picked
    pixels are the union of ``edge_pixels`` and ``nonplanar_pixels``."""
    setup = _scene()
    n, m = 2, 4
    coarse = trace_camera(setup, n)
    rays = trace_camera(setup, n, surface_refine=m)
    before = to_np(coarse.surface).reshape(HEIGHT, WIDTH, n * n, 3)
    got = to_np(rays.surface).reshape(HEIGHT, WIDTH, n * n, 3).mean(axis=2)
    py, px = surface_pixels(before)
    union = np.zeros((HEIGHT, WIDTH), int)
    union[edge_pixels(before)] = 1
    union[nonplanar_pixels(before)] = 1
    assert sorted(zip(py, px)) == sorted(zip(*np.nonzero(union)))
    assert rays.refined == py.size and 0 < py.size < WIDTH * HEIGHT
    *_, L, robust, _, _ = brute_force(setup, *_fine_film(py, px, n, m, True))
    ok = robust.reshape(py.size, -1).all(axis=1)               # every fine ray away from edges
    assert ok.mean() > 0.5
    np.testing.assert_allclose(got[py[ok], px[ok]], L.reshape(py.size, -1, 3).mean(axis=1)[ok],
                               rtol=2e-4, atol=1e-7)
    refined = np.zeros((HEIGHT, WIDTH), bool)
    refined[py, px] = True
    before = before.mean(axis=2)
    np.testing.assert_array_equal(got[~refined], before[~refined])
    fine = brute_force(setup, *film_grid(WIDTH, HEIGHT, 16))[3].reshape(
        HEIGHT, WIDTH, -1, 3).mean(axis=2)
    floor = 1e-3 * np.percentile(fine.mean(-1), 99)
    err = np.abs(got - fine).max(-1) / np.maximum(fine.mean(-1), floor)
    assert err[~refined].max() <= 0.02, err[~refined].max()        # the refinement tolerance
    assert np.abs(got - fine).sum() < 0.2 * np.abs(before - fine).sum()
    assert trace_camera(setup, 1, surface_refine=m).refined == 0       # pixel centres: no grid