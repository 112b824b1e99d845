"""The peer: shadow-map ray marching, what users would pick instead of the epipolar method.

Per camera ray, ``steps`` stratified samples (cell midpoints) between the near clip and the
surface (or far clip), each looking visibility up in the light's shadow map (nearest texel,
``shadow_map.ShadowMap.lookup``) and evaluating the single-scattering integrand exactly:

* ``"equiangular"``: uniform in the angle gamma at the light (equiangular sampling):
  ``L_in = sigma_s I / (D sin beta) * sum_j k(beta, gamma_j) V_j w_j dgamma`` (docs/design.md §2);
* ``"uniform"``: uniform in t: ``L_in = sum_j sigma_s I rho exp(-sigma_t (t + d)) / d^2 V_j w_j dt``
  (sky rays are marched to where the transmittance falls below 1e-4, or the far clip).

Attenuation is counted from the ray origin (near clip), as volpath does; the surface term is
the pipeline's (``depth.trace_camera``).

The sun (``directional``, in a bounded fog) is marched uniformly in t over each ray's fog
segment ``[t0, t1]`` (there is no light position to place samples around), visibility from
its orthographic map (``shadow_map.SunMap``), the sun path ``l`` exact
(``volume.exit_length``): ``L_in = sum_j sigma_s E rho(cos beta) exp(-sigma_t (t_j - t0 + l_j))
V_j dt``.
"""
from __future__ import annotations

import time

import drjit as dr
import mitsuba as mi
import numpy as np

from .depth import pixels, trace_camera
from .epipolar import gamma_at, make_frame, view_angles
from .lowrank import phase_hg
from .scene import SceneSetup, load_scene, vec3
from .shadow_map import render_shadow_map, render_sun_map
from .volume import exit_length, fog_segment

PLACEMENTS = ("equiangular", "uniform")
SHADOW_BIAS = 1e-3   # relative: a sample is lit when the map's distance exceeds (1 - bias) d


def march(setup: SceneSetup, rays, smap, steps: int, placement: str = "equiangular") -> mi.Color3f:
    """In-scatter of ``rays`` (``depth.CameraRays``) by ray marching (module docstring)."""
    if placement not in PLACEMENTS:
        raise ValueError(f"placement={placement!r}: supported: {', '.join(PLACEMENTS)}")
    light, med = setup.light, setup.medium
    frame = make_frame(setup.camera.origin, light.position)
    C, L = vec3(frame.C, mi.Point3f), vec3(frame.L, mi.Point3f)
    sig = vec3(med.sigma_t, mi.Color3f)
    w = rays.direction
    t0 = rays.start
    if placement == "equiangular":
        beta, _ = view_angles(frame, w)
        g0, g1 = gamma_at(beta, t0, frame.D), gamma_at(beta, rays.depth, frame.D)
        dg = (g1 - g0) / steps
    else:
        t1 = dr.minimum(rays.depth, t0 + 9.2 / max(float(np.min(med.sigma_t)), 1e-6))
        dt = (t1 - t0) / steps
    total = dr.zeros(mi.Color3f, dr.width(t0))

    def cond(j, total):
        return j < steps

    def body(j, total):
        if placement == "equiangular":
            g = g0 + (mi.Float(j) + 0.5) * dg
            s = dr.maximum(dr.sin(beta + g), 1e-12)
            t = frame.D * dr.sin(g) / s
            weight = dg / (frame.D * dr.maximum(dr.sin(beta), 1e-12))
        else:
            t = t0 + (mi.Float(j) + 0.5) * dt
            weight = dt
        x = C + t * w
        to_x = x - L
        d = dr.norm(to_x)
        dir_ = to_x / d
        lit = smap.lookup(dir_) > d * (1 - SHADOW_BIAS)
        cos_theta = -dr.dot(dir_, w)   # deviation: light travels along dir_, then along -w
        f = phase_hg(cos_theta, med.g) * light.weight(dir_) * dr.exp(-sig * (t - t0 + d))
        if placement == "uniform":
            f = f / dr.square(d)
        return j + 1, dr.select(lit & (d > 0), total + f * weight, total)

    _, total = dr.while_loop((mi.UInt32(0), total), cond, body, label="raymarch")
    return total * vec3(med.sigma_s * light.intensity, mi.Color3f)


def march_sun(setup: SceneSetup, rays, smap, steps: int) -> mi.Color3f:
    """In-scatter of the sun (``setup.light``, directional) by uniform marching over the fog
    segment of each ray (module docstring)."""
    light, med = setup.light, setup.medium
    t0, t1 = fog_segment(setup.volume, setup.camera.origin, rays.direction, rays.start,
                         rays.depth)
    dt = (t1 - t0) / steps
    a, C = vec3(light.axis), vec3(setup.camera.origin, mi.Point3f)
    sig = vec3(med.sigma_t, mi.Color3f)
    rho = phase_hg(dr.dot(rays.direction, a), med.g)

    def body(j, total):
        t = t0 + (mi.Float(j) + 0.5) * dt
        x = C + t * rays.direction
        lit = dr.dot(x, a) > smap.occluder(x)
        f = dr.exp(-sig * (t - t0 + exit_length(setup.volume, x, light.axis)))
        return j + 1, dr.select(lit, total + f * dt, total)

    _, total = dr.while_loop((mi.UInt32(0), dr.zeros(mi.Color3f, dr.width(t0))),
                             lambda j, total: j < steps, body, label="raymarch_sun")
    return total * rho * vec3(med.sigma_s * light.intensity, mi.Color3f)


def render_raymarch(scene, steps: int = 64, shadow_map_size: int = 1024,
                    placement: str = "equiangular"):
    """(image, inscatter, timings) of the ray-marching peer; images numpy HxWx3; timings: s
    per stage (depth, shadow_map, march, image: the numpy images) and their total."""
    setup = scene if isinstance(scene, SceneSetup) else load_scene(scene)
    cam = setup.camera
    timings, t = {}, time.perf_counter()
    rays = trace_camera(setup)
    dr.sync_thread()
    timings["depth"], t = time.perf_counter() - t, time.perf_counter()
    sun = setup.light.kind == "directional"
    if sun:                       # no light position: uniform in t whatever the placement
        smap = render_sun_map(setup.scene, setup.light.axis, shadow_map_size)
    else:
        smap = render_shadow_map(setup.scene, setup.light, shadow_map_size)
    dr.sync_thread()
    timings["shadow_map"], t = time.perf_counter() - t, time.perf_counter()
    if setup.medium is None:
        ins = dr.zeros(mi.Color3f, dr.width(rays.depth))
    else:
        ins = march_sun(setup, rays, smap, steps) if sun else march(setup, rays, smap, steps,
                                                                     placement)
    dr.eval(ins)
    dr.sync_thread()
    timings["march"], t = time.perf_counter() - t, time.perf_counter()
    inscatter, surface = pixels(ins, cam), pixels(rays.surface, cam)
    image = surface + inscatter
    timings["image"] = time.perf_counter() - t            # the numpy images, as ``render``'s
    timings["total"] = sum(timings.values())
    return image, inscatter, timings
