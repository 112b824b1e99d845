"""Step 1b: shadow map from the light: radial distance to the first surface per texel.

A point light gets a cube map (6 faces of ``res x res``); a spot light one frustum face around
its axis covering the cone (a cube map when the cone is too wide for one face); the sun an
orthographic map (``SunMap``).
Texel (i, j) of a face with frame (right, up, forward) and half-width ``tan_half`` looks along
``forward + tan_half * ((2 (i + 0.5) / res - 1) right + (2 (j + 0.5) / res - 1) up)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from .scene import corners, vec3

MAX_SPOT_FACE_ANGLE = math.radians(75)   # wider cones use a cube map


@dataclass
class ShadowMap:
    """``distance[face, j, i]`` flattened (Float, world units, inf where nothing is hit)."""
    distance: mi.Float
    faces: np.ndarray      # (F, 3, 3): rows right, up, forward
    tan_half: float
    res: int
    origin: np.ndarray

    def lookup(self, d: mi.Vector3f) -> mi.Float:
        """Distance stored in the texel that direction ``d`` (from the light) falls into."""
        n = len(self.faces)
        if n == 1:
            face = mi.UInt32(0)
        else:  # cube faces ordered +x -x +y -y +z -z
            ax, ay, az = dr.abs(d.x), dr.abs(d.y), dr.abs(d.z)
            face = dr.select((ax >= ay) & (ax >= az), dr.select(d.x > 0, 0, 1),
                             dr.select(ay >= az, dr.select(d.y > 0, 2, 3), dr.select(d.z > 0, 4, 5)))
            face = mi.UInt32(face)
        rows = [mi.Vector3f(*(dr.gather(mi.Float, mi.Float(self.faces[:, r, c].astype(np.float32)),
                                        face) for c in range(3))) for r in range(3)]
        fwd = dr.dot(d, rows[2])
        x = dr.dot(d, rows[0]) / (fwd * self.tan_half)
        y = dr.dot(d, rows[1]) / (fwd * self.tan_half)
        inside = (fwd > 0) & (dr.abs(x) <= 1) & (dr.abs(y) <= 1)
        i = dr.clip(mi.Int32(dr.floor((x + 1) * 0.5 * self.res)), 0, self.res - 1)
        j = dr.clip(mi.Int32(dr.floor((y + 1) * 0.5 * self.res)), 0, self.res - 1)
        idx = mi.UInt32((mi.Int32(face) * self.res + j) * self.res + i)
        return dr.select(inside, dr.gather(mi.Float, self.distance, idx, inside), dr.inf)


def _cube_faces() -> np.ndarray:
    faces = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            fwd = np.zeros(3)
            fwd[axis] = sign
            up = np.array([0.0, 0.0, 1.0]) if axis == 1 else np.array([0.0, 1.0, 0.0])
            right = np.cross(up, fwd)
            faces.append([right, np.cross(fwd, right), fwd])
    return np.array(faces)


def light_faces(light) -> tuple[np.ndarray, float]:
    """Face frames and half-width for ``light`` (see module docstring)."""
    cone = light.cone()
    if cone is not None and cone[1] <= MAX_SPOT_FACE_ANGLE:
        fwd = np.asarray(cone[0], np.float64)
        right, up = (np.array(v, np.float64) for v in
                     mi.scalar_rgb.coordinate_system(mi.ScalarVector3f(fwd)))
        return np.array([[right, up, fwd]]), math.tan(cone[1]) * (1 + 1e-4)
    return _cube_faces(), 1.0


def render_shadow_map(scene: mi.Scene, light, res: int) -> ShadowMap:
    """Trace one ray per texel from the light position (see module docstring)."""
    faces, tan_half = light_faces(light)
    n = len(faces)
    idx = dr.arange(mi.UInt32, n * res * res)
    face, texel = idx // (res * res), idx % (res * res)
    x = (2.0 * (mi.Float(texel % res) + 0.5) / res - 1.0) * tan_half
    y = (2.0 * (mi.Float(texel // res) + 0.5) / res - 1.0) * tan_half
    rows = [mi.Vector3f(*(dr.gather(mi.Float, mi.Float(faces[:, r, c].astype(np.float32)), face)
                          for c in range(3))) for r in range(3)]
    d = dr.normalize(rows[2] + x * rows[0] + y * rows[1])
    distance = trace_distance(scene, light.position, d, coherent=True)
    dr.eval(distance)            # the map must not keep a reference to the scene's BVH
    return ShadowMap(distance, faces, tan_half, res, np.asarray(light.position))


def trace_distance(scene: mi.Scene, origin, d: mi.Vector3f, active=True,
                   coherent: bool = False) -> mi.Float:
    """Distance from ``origin`` along unit ``d`` to the first surface (inf if none);
    ``coherent``: neighbouring lanes hold neighbouring rays (Embree's coherent mode)."""
    pi = scene.ray_intersect_preliminary(mi.Ray3f(vec3(origin, mi.Point3f), d),
                                         coherent=coherent, active=active)
    return dr.select(pi.is_valid(), pi.t, dr.inf)


@dataclass
class SunMap:
    """Orthographic shadow map of the sun (axis ``a`` towards it): texel (i, j) is the sun ray
    through ``(u0 + (i + 1/2) cell) e1 + (v0 + (j + 1/2) cell) e2`` (``e1, e2, a`` = ``axes``,
    world coordinates), traced along ``-a`` from the axial position ``top`` beyond every
    shape; ``distance[j, i]`` to its first hit (inf: none)."""
    distance: mi.Float
    axes: np.ndarray     # (3, 3) rows e1, e2, a
    u0: float
    v0: float
    cell: float
    res: int
    top: float

    def occluder(self, x: mi.Point3f) -> mi.Float:
        """Axial position ``p = y . a`` of the first occluder met from the sun on the sun ray
        through the points ``x`` (nearest texel; -inf where nothing is hit)."""
        e1, e2, _ = (vec3(r) for r in self.axes)
        i = mi.Int32(dr.floor((dr.dot(x, e1) - self.u0) / self.cell))
        j = mi.Int32(dr.floor((dr.dot(x, e2) - self.v0) / self.cell))
        inside = (i >= 0) & (i < self.res) & (j >= 0) & (j < self.res)
        r = dr.gather(mi.Float, self.distance, mi.UInt32(j * self.res + i), inside)
        return dr.select(inside & dr.isfinite(r), self.top - r, -dr.inf)


def render_sun_map(scene: mi.Scene, axis, res: int) -> SunMap:
    """One sun ray per texel over the square that holds the scene's bounding box seen along
    the unit ``axis`` towards the sun (``a``; ``e1, e2`` Mitsuba's ``coordinate_system(a)``,
    as in ``sun_pass.sun_frame``)."""
    a = np.asarray(axis, np.float64)
    axes = np.stack([a, *(np.array(e, np.float64) for e in
                          mi.scalar_rgb.coordinate_system(mi.ScalarVector3f(a)))])[[1, 2, 0]]
    seen = corners(scene.bbox()) @ axes.T
    lo, hi = seen.min(axis=0), seen.max(axis=0)
    cell = float(max(hi[0] - lo[0], hi[1] - lo[1], 1e-6)) * (1 + 1e-4) / res
    top = float(hi[2]) + 1.0
    idx = dr.arange(mi.UInt32, res * res)
    u = float(lo[0]) + (mi.Float(idx % res) + 0.5) * cell
    v = float(lo[1]) + (mi.Float(idx // res) + 0.5) * cell
    e1, e2, a = (vec3(r) for r in axes)
    pi = scene.ray_intersect_preliminary(mi.Ray3f(mi.Point3f(u * e1 + v * e2 + top * a), -a),
                                         coherent=True)
    distance = dr.select(pi.is_valid(), pi.t, dr.inf)
    dr.eval(distance)
    return SunMap(distance, axes, float(lo[0]), float(lo[1]), cell, res, top)
