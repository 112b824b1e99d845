"""Directional light (Mitsuba 3.9 ``directional``, the sun): irradiance ``E`` (RGB, W/m^2)
arriving along parallel rays; ``axis`` is the unit vector from the scene towards the sun
(Mitsuba's ``direction`` is the way the light travels: ``axis = -direction``, the emitter's
``to_world`` +z). Its epipolar pass is ``sun_pass``."""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ..scene import read_matrix, read_vector, vec3

RAY_EPSILON = float(dr.epsilon(mi.Float)) * 1500   # Mitsuba's math::RayEpsilon (float32)


@dataclass(frozen=True)
class DirectionalLight:
    """A light at infinity: every point receives ``E`` from ``axis`` unless shadowed."""
    id: str
    axis: np.ndarray        # (3,) unit, towards the sun
    intensity: np.ndarray   # (3,) irradiance E, W/m^2 (``intensity`` so checks read it alike)
    centre: np.ndarray      # (3,) and radius R of the scene's bounding sphere (Mitsuba's)
    radius: float
    kind = "directional"
    position = None         # at infinity
    weighted = False
    weight_edges = False

    def weight(self, direction: mi.Vector3f):
        """Weight of the sun's rays: 1."""
        return mi.Float(1.0)

    def incident(self, si: mi.SurfaceInteraction3f):
        """At surface points ``si``: (``axis``, the distance ``2 max(R, |p - c|)`` at which
        Mitsuba places the sun, the shadow ray to there, ``E``): volpath's own sample, so
        that a shadow ray grazing an edge decides as volpath's does."""
        wl = dr.zeros(mi.Vector3f, dr.width(si.p)) + vec3(self.axis)
        dist = 2.0 * dr.maximum(self.radius, dr.norm(si.p - vec3(self.centre, mi.Point3f)))
        return wl, dist, si.spawn_ray_to(si.p + wl * dist), vec3(self.intensity, mi.Color3f)

    def key(self) -> tuple:
        return (self.kind, *np.round(self.axis, 9))

    def reaches(self, vertices: np.ndarray) -> bool:
        """Whether the light reaches some point (it reaches every unshadowed one)."""
        return bool(np.any(self.intensity > 0))

    def passes(self) -> list:
        return [self]

    @classmethod
    def from_params(cls, id: str, params, bbox) -> DirectionalLight:
        """From the emitter's ``mi.traverse`` parameters and the bounding box of the whole
        scene (the fog boundary included, as Mitsuba's ``set_scene`` takes it)."""
        z = read_matrix(params["to_world"])[:3, 2]
        sphere = bbox.bounding_sphere()
        radius = max(float(sphere.radius) * (1 + RAY_EPSILON), RAY_EPSILON)
        return cls(id, -z / np.linalg.norm(z), read_vector(params["irradiance.value"]),
                   np.array(sphere.center, np.float64), radius)
