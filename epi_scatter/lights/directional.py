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

FAR = 1e30   # world units: the distance to the sun where a finite one is needed


@dataclass(frozen=True)
class DirectionalLight:
    """A light at infinity: every point receives ``E`` from ``axis`` unless shadowed."""
    id: str
    axis: np.ndarray        # (3,) unit, towards the sun
    intensity: np.ndarray   # (3,) irradiance E, W/m^2 (``intensity`` so checks read it alike)
    kind = "directional"
    position = None         # at infinity
    weighted = False
    weight_edges = False

    def weight(self, direction: mi.Vector3f):
        """Weight of the sun's rays: 1."""
        return mi.Float(1.0)

    def incident(self, si: mi.SurfaceInteraction3f):
        """At surface points ``si``: (``axis``, ``FAR``, shadow ray along it, ``E``)."""
        wl = dr.zeros(mi.Vector3f, dr.width(si.p)) + vec3(self.axis)
        return wl, mi.Float(FAR), si.spawn_ray(wl), vec3(self.intensity, mi.Color3f)

    def key(self) -> tuple:
        return (self.kind, *np.round(self.axis, 9))

    def reaches(self, vertices: np.ndarray) -> bool:
        """Whether the light reaches some point (it reaches every unshadowed one)."""
        return bool(np.any(self.intensity > 0))

    def passes(self) -> list:
        return [self]

    @classmethod
    def from_params(cls, id: str, params) -> DirectionalLight:
        z = read_matrix(params["to_world"])[:3, 2]
        return cls(id, -z / np.linalg.norm(z), read_vector(params["irradiance.value"]))
