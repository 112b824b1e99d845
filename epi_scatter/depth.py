"""Step 1a: depth map and attenuated surface radiance from the camera.

One ray per pixel centre (or an n x n stratified grid per pixel), Mitsuba's own camera rays:
they start at the near clip and end at the far clip, as volpath's do, and distances are
measured from the camera position. For a surface hit at ``t_s`` from the ray origin:
``L_surf = exp(-sigma_t t_s) * f_r cos * I w / d^2 * exp(-sigma_t d) * V`` with ``d`` the
hit-light distance, ``w`` the spot weight, ``V`` exact visibility (``scene.ray_test``).
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from .scene import SceneSetup, vec3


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


def pixel_samples(width: int, height: int, subpixels: int = 1) -> mi.Point2f:
    """Film positions in [0,1]^2: an n x n stratified grid of cell centres in every pixel."""
    n = subpixels
    idx = dr.arange(mi.UInt32, width * height * n * n)
    pix, sub = idx // (n * n), idx % (n * n)
    x = mi.Float(pix % width) + (mi.Float(sub % n) + 0.5) / n
    y = mi.Float(pix // width) + (mi.Float(sub // n) + 0.5) / n
    return mi.Point2f(x / width, y / height)


def spot_weight(light, direction: mi.Vector3f):
    """Mitsuba's spot falloff for unit directions leaving the light (1 for a point light)."""
    if light.kind == "point":
        return mi.Float(1.0)
    cos_t = dr.dot(direction, vec3(light.axis))
    theta = dr.acos(dr.clip(cos_t, -1.0, 1.0))
    return dr.clip((light.cutoff - theta) / (light.cutoff - light.beam_width), 0.0, 1.0)


def trace_camera(setup: SceneSetup, subpixels: int = 1) -> CameraRays:
    """Camera rays, their depth and the surface term (see module docstring)."""
    cam, light, med = setup.camera, setup.light, setup.medium
    sensor = setup.scene.sensors()[0]
    ray, _ = sensor.sample_ray(0.0, 0.0, pixel_samples(cam.width, cam.height, subpixels),
                               mi.Point2f(0.5))
    si = setup.scene.ray_intersect(ray)
    hit = si.is_valid()
    start = dr.norm(ray.o - vec3(cam.origin, mi.Point3f))
    depth = start + dr.select(hit, si.t, ray.maxt)
    to_light = vec3(light.position, mi.Point3f) - si.p
    dist = dr.norm(to_light)
    wl = to_light / dist
    visible = hit & ~setup.scene.ray_test(si.spawn_ray_to(vec3(light.position, mi.Point3f)), hit)
    f = si.bsdf().eval(mi.BSDFContext(), si, si.to_local(wl), hit)
    sig = vec3(med.sigma_t if med is not None else np.zeros(3), mi.Color3f)
    atten = dr.exp(-sig * (dr.select(hit, si.t, 0.0) + dist))
    surface = dr.select(visible, f * vec3(light.intensity, mi.Color3f) * spot_weight(light, -wl)
                        * atten / dr.square(dist), 0.0)
    rays = CameraRays(ray.d, start, depth, surface, cam.width, cam.height, subpixels)
    dr.eval(rays.direction, rays.start, rays.depth, rays.surface)   # no reference to the scene
    return rays
