"""Step 1a: depth map and attenuated surface radiance from the camera.

One ray per pixel centre (or an n x n stratified grid per pixel), Mitsuba's own camera rays:
they start at the near clip and end at the far clip, as volpath's do, and distances are
measured from the camera position. For a surface hit at ``t_s`` from the ray origin:
``L_surf = exp(-sigma_t t_s) * f_r cos * I w / d^2 * exp(-sigma_t d) * V`` with ``d`` the
hit-light distance, ``w`` the light's weight (spot falloff, texture), ``V`` exact visibility
(``scene.ray_test``), summed over the lights (the sun: ``E`` in place of ``I w / d^2``,
``Light.incident``). With a fog volume (``volume``) ``t_s`` and ``d``
are the lengths of the two paths inside it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from .scene import SceneSetup, vec3
from .volume import ray_interval


@dataclass
class CameraRays:
    """Per camera ray (flattened, ``width * height * subpixels^2`` entries, pixel-major)."""
    direction: mi.Vector3f    # unit world direction
    start: mi.Float           # distance from the camera to the ray origin (near clip)
    depth: mi.Float           # distance from the camera to the first surface or the far clip
    surface: mi.Color3f       # attenuated, shadowed direct light from the surface
    width: int
    height: int
    subpixels: int
    refined: int = 0          # pixels whose surface term was refined (``refine_surface``)


def pixel_samples(width: int, height: int, subpixels: int = 1) -> mi.Point2f:
    """Film positions in [0,1]^2: an n x n stratified grid of cell centres in every pixel."""
    n = subpixels
    idx = dr.arange(mi.UInt32, width * height * n * n)
    pix, sub = idx // (n * n), idx % (n * n)
    x = mi.Float(pix % width) + (mi.Float(sub % n) + 0.5) / n
    y = mi.Float(pix // width) + (mi.Float(sub // n) + 0.5) / n
    return mi.Point2f(x / width, y / height)


def per_ray(values, cam, n: int = 1) -> np.ndarray:
    """Per-ray Dr.Jit values (``pixel_samples``' order) as numpy HxW(xN)(x3), N = n*n
    subpixel rays."""
    a = np.asarray(values)
    a = a.T if a.ndim == 2 else a
    a = a.reshape(cam.height, cam.width, n * n, *a.shape[1:])
    return a[:, :, 0] if n == 1 else a


def pixels(values, cam, n: int = 1) -> np.ndarray:
    """Per-ray values as an HxW(x3) numpy image (float32), the mean of each pixel's n x n
    subpixel rays."""
    if n == 1:                          # one ray per pixel: its value
        return per_ray(values, cam, 1).astype(np.float32)
    a = np.asarray(values, dtype=np.float64)
    a = a.T if a.ndim == 2 else a
    return a.reshape(cam.height, cam.width, n * n, *a.shape[1:]).mean(axis=2).astype(np.float32)


def _shade(setup: SceneSetup, ray, lights):
    """(hit, t, surface) of camera rays: the module docstring's attenuated, shadowed surface
    term, summed over ``lights``."""
    med, volume = setup.medium, setup.volume
    si = setup.scene.ray_intersect(ray, +mi.RayFlags.All, True)   # coherent: pixel order
    hit = si.is_valid()
    sig = vec3(med.sigma_t if med is not None else np.zeros(3), mi.Color3f)
    surface = dr.zeros(mi.Color3f, dr.width(hit))
    t_s = dr.select(hit, si.t, 0.0)
    if volume is not None:                  # only the part inside the volume attenuates
        t_s = ray_interval(volume, ray.o, ray.d, 0.0, t_s).length(0.0, t_s)
    for light in lights:
        wl, dist, shadow_ray, value = light.incident(si)
        visible = hit & ~setup.scene.ray_test(shadow_ray, True, hit)   # coherent: one light
        f = si.bsdf().eval(mi.BSDFContext(), si, si.to_local(wl), hit)
        d_l = dist if volume is None else ray_interval(volume, si.p, wl, 0.0, dist).length(
            0.0, dist)
        surface += dr.select(visible, f * value * dr.exp(-sig * (t_s + d_l)), 0.0)
    return hit, si.t, surface


REFINE_TOL = 0.02   # sub-sample range, relative to the pixel, above which a pixel is refined


def edge_pixels(values: np.ndarray):
    """(py, px) of the pixels whose n x n sub-samples (``values``: H x W x n^2 x 3) differ by
    more than ``REFINE_TOL`` times their mean (floor: 1e-3 of the image's 99th percentile),
    and of their 8 neighbours: an edge runs through them."""
    H, W = values.shape[:2]
    lum = values.mean(axis=3)
    mean = lum.mean(axis=2)
    floor = 1e-3 * float(np.percentile(mean, 99))
    flag = (lum.max(axis=2) - lum.min(axis=2)) > REFINE_TOL * np.maximum(mean, floor)
    grown = flag.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            grown[max(dy, 0):H + min(dy, 0), max(dx, 0):W + min(dx, 0)] |= \
                flag[max(-dy, 0):H + min(-dy, 0), max(-dx, 0):W + min(-dx, 0)]
    return np.nonzero(grown)


def nonplanar_pixels(values: np.ndarray):
    """(py, px) of the pixels whose n x n sub-samples (``values``: H x W x n^2 x 3, the cell
    centres) the grid average may integrate badly, judged as the antialiased oracle does: the
    luminance leaves its least-squares plane over the pixel (which the average integrates
    exactly) by more than ``REFINE_TOL`` times the pixel's value (floor: 1e-3 of the image's
    99th percentile), or neither of two 4-neighbours' planes, extrapolated by one pixel,
    predicts the other (an edge between their sub-samples)."""
    k = values.shape[2]
    n = math.isqrt(k)
    lum = values.mean(axis=3)
    j = np.arange(k)
    X = np.column_stack([np.ones(k), (j % n + 0.5) / n - 0.5, (j // n + 0.5) / n - 0.5])
    plane = lum @ np.linalg.pinv(X).T                  # per pixel: mean, x and y slopes
    mean = plane[..., 0]
    thr = REFINE_TOL * np.maximum(mean, 1e-3 * float(np.percentile(mean, 99)))
    flag = np.abs(lum - plane @ X.T).max(axis=2) > thr
    for axis in (1, 0):                                # x neighbours, then y neighbours
        lo = (slice(None), slice(None, -1)) if axis else (slice(None, -1), slice(None))
        hi = (slice(None), slice(1, None)) if axis else (slice(1, None), slice(None))
        slope, t = plane[..., 2 - axis], np.maximum(thr[lo], thr[hi])
        bad = ((np.abs(mean[hi] - mean[lo] - slope[lo]) > t)
               & (np.abs(mean[lo] - mean[hi] + slope[hi]) > t))
        flag[lo] |= bad
        flag[hi] |= bad
    return np.nonzero(flag)


def fine_offsets(subpixels: int, refine: int, latin: bool = False) -> np.ndarray:
    """Positions in the unit pixel, (count, 2): ``m^2`` per sub-pixel cell (cells row-major),
    the centres of the cell's ``m x m`` grid; or (``latin``) the pixel's Fibonacci lattice of
    ``K = F_k`` points, the least Fibonacci number >= ``n^2 m^2``, point ``j`` at
    ``((j + 1/2) / K, ((j F_(k-1) mod K) + 1/2) / K)``. The lattice's points project onto the
    ``K`` midpoints of both axes: an edge along a pixel row or column (a sliver thinner than a
    grid square) is integrated to within ``1/(2K)`` of its jump, against ``1/(2nm)`` on the
    grid."""
    n, m = subpixels, refine
    if latin:
        g, K = 1, 2
        while K < n * n * m * m:
            g, K = K, g + K
        j = np.arange(K)
        return np.column_stack([(j + 0.5) / K, ((j * g) % K + 0.5) / K])
    cell, j = np.divmod(np.arange(n * n * m * m), m * m)
    cy, cx = np.divmod(cell, n)
    return np.column_stack([(cx + (j % m + 0.5) / m) / n, (cy + (j // m + 0.5) / m) / n])


def fine_rays(setup: SceneSetup, py, px, offsets: np.ndarray):
    """Camera rays through the points ``offsets`` (``fine_offsets``) of each pixel (py, px),
    pixel-major."""
    cam = setup.camera
    x = (px[:, None] + offsets[None, :, 0]).ravel() / cam.width
    y = (py[:, None] + offsets[None, :, 1]).ravel() / cam.height
    return setup.scene.sensors()[0].sample_ray(
        0.0, 0.0, mi.Point2f(mi.Float(x.astype(np.float32)), mi.Float(y.astype(np.float32))),
        mi.Point2f(0.5))[0]


def refine_cells(setup: SceneSetup, values: mi.Color3f, subpixels: int, refine: int, pick,
                 fine_values, latin: bool = False):
    """``values`` of n x n sub-pixel rays (Dr.Jit colours, pixel-major), with the pixels that
    ``pick`` selects (from them as H x W x n^2 x 3; ``surface_pixels``, ``nonplanar_pixels``)
    recomputed from the colours ``fine_values(rays)`` of their ``fine_rays`` through the
    ``fine_offsets``: each cell the mean of its ``refine^2`` grid points, or (``latin``) every
    cell the mean of the pixel's lattice. Returns (values, number of refined pixels)."""
    cam, n, m = setup.camera, subpixels, refine
    s = np.asarray(values, np.float64).T.reshape(cam.height, cam.width, n * n, 3)
    py, px = pick(s)
    if py.size == 0:
        return values, 0
    off = fine_offsets(n, m, latin)
    fine = np.asarray(fine_values(fine_rays(setup, py, px, off)), np.float64).T
    s[py, px] = fine.reshape(py.size, 1 if latin else n * n, -1, 3).mean(axis=2)
    flat = s.reshape(-1, 3).astype(np.float32)
    return mi.Color3f(*(mi.Float(flat[:, c]) for c in range(3))), int(py.size)


def surface_pixels(values: np.ndarray):
    """(py, px) of the pixels whose surface term is refined: ``edge_pixels`` (sub-samples that
    differ) and ``nonplanar_pixels`` (whose neighbour test also finds an edge that passes
    between the sub-samples, e.g. a lit face seen edge-on, thinner than a cell, that no
    sub-sample of the pixel or of its neighbours hits)."""
    flag = np.zeros(values.shape[:2], bool)
    flag[edge_pixels(values)] = True
    flag[nonplanar_pixels(values)] = True
    return np.nonzero(flag)


def refine_surface(setup: SceneSetup, surface: mi.Color3f, subpixels: int, refine: int,
                   lights):
    """Surface term of n x n sub-pixel rays, with the ``surface_pixels`` recomputed on the
    pixel's Fibonacci lattice of at least ``n^2 refine^2`` points (``refine_cells``, latin:
    faces seen edge-on leave lit slivers along pixel rows and columns, thinner than a grid
    square), every cell set to the pixel's mean. Returns (surface, number of refined
    pixels)."""
    return refine_cells(setup, surface, subpixels, refine, surface_pixels,
                        lambda ray: _shade(setup, ray, lights)[2], latin=True)


def ray_extent(setup: SceneSetup, ray, hit, t):
    """(start, depth) of camera rays: distances from the camera to the ray origin (the near
    clip) and to the first hit (or the far clip)."""
    start = dr.norm(ray.o - vec3(setup.camera.origin, mi.Point3f))
    return start, start + dr.select(hit, t, ray.maxt)


def trace_camera(setup: SceneSetup, subpixels: int = 1, surface_refine: int = 1,
                 lights=None) -> CameraRays:
    """Camera rays, their depth and the surface term of ``lights`` (default: the scene's) (see
    module docstring); with ``subpixels > 1`` and ``surface_refine > 1`` the surface term of
    ``surface_pixels`` is refined (``refine_surface``)."""
    lights = setup.lights if lights is None else lights
    cam = setup.camera
    sensor = setup.scene.sensors()[0]
    ray, _ = sensor.sample_ray(0.0, 0.0, pixel_samples(cam.width, cam.height, subpixels),
                               mi.Point2f(0.5))
    hit, t, surface = _shade(setup, ray, lights)
    start, depth = ray_extent(setup, ray, hit, t)
    refined = 0
    if subpixels > 1 and surface_refine > 1:
        dr.eval(surface)
        surface, refined = refine_surface(setup, surface, subpixels, surface_refine, lights)
    rays = CameraRays(ray.d, start, depth, surface, cam.width, cam.height, subpixels, refined)
    dr.eval(rays.direction, rays.start, rays.depth, rays.surface)   # no reference to the scene
    return rays
