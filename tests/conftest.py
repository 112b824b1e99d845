"""Shared helpers and fixtures of the stage tests: small ``load_dict`` scenes and a numpy
brute-force pinhole camera (the independent model the fast stages are checked against)."""
from __future__ import annotations

import math
from pathlib import Path

import epi_scatter  # noqa: F401  (selects LLVM and the variant before mitsuba/drjit)
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from epi_scatter.scene import load_scene

SCENE_DIR = Path(__file__).resolve().parent.parent / "mitsuba_scenes"
SCENE_STEMS = sorted(p.stem for p in SCENE_DIR.glob("*.xml"))


# ------------------------------------------------------------------------------------------
# Scene dicts
# ------------------------------------------------------------------------------------------
def diffuse(r=0.6):
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": [r, r, r]}}


def medium_dict(sigma_t=0.1, albedo=0.8, g=None):
    phase = {"type": "isotropic"} if g is None else {"type": "hg", "g": float(g)}
    return {"type": "homogeneous", "sigma_t": float(sigma_t), "albedo": float(albedo),
            "phase": phase}


def camera_dict(origin, target, up=(0, 1, 0), fov=45.0, width=24, height=24, medium=True,
                near_clip=None, far_clip=None, sigma_t=0.1, albedo=0.8, g=None):
    cam = {"type": "perspective", "fov": float(fov),
           "to_world": mi.ScalarTransform4f().look_at(origin=list(map(float, origin)),
                                                      target=list(map(float, target)),
                                                      up=list(map(float, up))),
           "film": {"type": "hdrfilm", "width": int(width), "height": int(height),
                    "rfilter": {"type": "box"}}}
    if medium:
        cam["medium"] = medium_dict(sigma_t, albedo, g)
    if near_clip is not None:
        cam["near_clip"] = float(near_clip)
    if far_clip is not None:
        cam["far_clip"] = float(far_clip)
    return cam


def point_light(position, intensity=10.0):
    return {"type": "point", "position": list(map(float, position)),
            "intensity": {"type": "rgb", "value": [float(intensity)] * 3}}


def spot_light(origin, target, intensity=50.0, cutoff=30.0, beam=20.0, up=(0, 1, 0)):
    return {"type": "spot", "cutoff_angle": float(cutoff), "beam_width": float(beam),
            "to_world": mi.ScalarTransform4f().look_at(origin=list(map(float, origin)),
                                                       target=list(map(float, target)),
                                                       up=list(map(float, up))),
            "intensity": {"type": "rgb", "value": [float(intensity)] * 3}}


def floor_dict(half=5.0, y=0.0, r=0.6):
    """Rectangle ``|x|, |z| <= half`` at height ``y``, facing +y."""
    T = mi.ScalarTransform4f()
    return {"type": "rectangle", "bsdf": diffuse(r),
            "to_world": T.translate([0.0, float(y), 0.0]).rotate([1, 0, 0], -90).scale(float(half))}


def sphere_dict(center, radius, r=0.6):
    return {"type": "sphere", "center": list(map(float, center)), "radius": float(radius),
            "bsdf": diffuse(r)}


def scene_dict(camera, light, **shapes):
    d = {"type": "scene", "camera": camera, "light": light}
    d.update(shapes)
    return d


def setup_of(d):
    return load_scene(d)


# ------------------------------------------------------------------------------------------
# Brute-force numpy camera (pinhole, Mitsuba's conventions: looks along local +z, film u = 0 is
# local +x, v = 0 local +y, fov along x, near/far clip planes at local z = near/far)
# ------------------------------------------------------------------------------------------
def film_grid(width, height, n=1):
    """Film positions (u, v) in [0,1] of an n x n grid of cell centres per pixel, in the order
    of ``epi_scatter.depth.pixel_samples`` (pixel-major, row-major, top row first)."""
    k = np.arange(width * height * n * n)
    pix, sub = k // (n * n), k % (n * n)
    x = pix % width + (sub % n + 0.5) / n
    y = pix // width + (sub // n + 0.5) / n
    return x / width, y / height


def camera_local_directions(camera, u, v):
    """Unit camera-space directions of film positions (u, v), float64 (N, 3)."""
    tx = math.tan(math.radians(camera.fov_x) / 2)
    ty = tx * camera.height / camera.width
    d = np.stack([(1 - 2 * np.asarray(u, np.float64)) * tx,
                  (1 - 2 * np.asarray(v, np.float64)) * ty, np.ones(np.size(u))], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def camera_directions(camera, u, v):
    """Unit world directions of film positions (u, v), float64 (N, 3)."""
    R = camera.to_world[:3, :3]
    d = camera_local_directions(camera, u, v) @ R.T
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def film_point_direction(camera, u, v):
    """One world direction through film position (u, v) (u, v may lie outside [0, 1])."""
    return camera_directions(camera, np.array([u]), np.array([v]))[0]


# ------------------------------------------------------------------------------------------
# numpy <-> Dr.Jit
# ------------------------------------------------------------------------------------------
def to_vec3(a, cls=None):
    a = np.asarray(a)
    cls = cls or mi.Vector3f
    return cls(*[mi.Float(np.ascontiguousarray(a[:, k], dtype=np.float32)) for k in range(3)])


def to_np(x):
    """Dr.Jit array (1D or 3-vector) as float64 numpy ((N,) or (N, 3))."""
    a = np.array(x, dtype=np.float64)
    return a.T if a.ndim == 2 else a


def slice_coordinate(sl, alpha):
    """numpy brute force of ``Slices.coordinate``: the position of alpha in the arc
    ``[alpha0, alpha0 + width]`` (just before it for an arc: negative), then the piecewise
    linear F of the knots, minus 0.5."""
    rel = np.mod(np.asarray(alpha, np.float64) - sl.alpha0, 2 * math.pi)
    if not sl.full_circle:
        rel = np.where(rel > 0.5 * (2 * math.pi + sl.width), rel - 2 * math.pi, rel)
    K = sl.knots.size - 1
    t = rel / sl.width * K
    k = np.clip(np.floor(t), 0, K - 1).astype(int)
    return sl.knots[k] + (t - k) * (sl.knots[k + 1] - sl.knots[k]) - 0.5


def trace_numpy_rays(scene, origins, dirs):
    """Distance to the first hit of each ray (inf: none), one Embree batch."""
    o = np.broadcast_to(np.asarray(origins, np.float64), np.shape(dirs))
    si = scene.ray_intersect(mi.Ray3f(to_vec3(o, mi.Point3f), to_vec3(dirs)))
    return np.where(to_np(si.is_valid()) > 0, to_np(si.t), np.inf)


# ------------------------------------------------------------------------------------------
# Fixtures
# ------------------------------------------------------------------------------------------
@pytest.fixture
def rng():
    return np.random.default_rng(20240613)


@pytest.fixture(scope="session")
def scene_path():
    return lambda stem: str(SCENE_DIR / f"{stem}.xml")


@pytest.fixture(scope="session")
def small_setup():
    """Cache of ``load_scene(mitsuba_scenes/<stem>.xml, res=res)``."""
    cache = {}

    def get(stem, res=32):
        key = (stem, res)
        if key not in cache:
            cache[key] = load_scene(str(SCENE_DIR / f"{stem}.xml"), res=res)
        return cache[key]
    return get


@pytest.fixture(autouse=True)
def _drjit_sync():
    yield
    dr.sync_thread()
