"""Point light: radiant intensity ``I`` (RGB, W/sr) from ``position``; ``I / d^2`` at distance d."""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ..scene import read_vector, vec3
from .cone import cone_meets_hull


@dataclass(frozen=True)
class PointLight:
    """Isotropic point light (Mitsuba ``point``)."""
    id: str
    position: np.ndarray    # (3,) world units
    intensity: np.ndarray   # (3,) W/sr
    kind = "point"
    weighted = False        # no weight per light ray (``weight`` is 1)
    weight_edges = False    # the weight has edges between light rays (a texture's)

    def weight(self, direction: mi.Vector3f):
        """Weight of the unit directions leaving the light: 1."""
        return mi.Float(1.0)

    def falloff(self, cos_theta):
        """numpy twin of ``weight``, as a function of the cosine to an axis: 1."""
        return np.ones_like(np.asarray(cos_theta, dtype=np.float64))

    def incident(self, si: mi.SurfaceInteraction3f):
        """At surface points ``si``: (unit direction ``wl`` to the light, distance, shadow ray,
        arriving radiant value ``I w(-wl) / d^2``)."""
        at = vec3(self.position, mi.Point3f)
        dist = dr.norm(at - si.p)
        wl = (at - si.p) / dist
        return (wl, dist, si.spawn_ray_to(at),
                vec3(self.intensity, mi.Color3f) * self.weight(-wl) / dr.square(dist))

    def key(self) -> tuple:
        """What the light's shadow map depends on (``FrameCache``)."""
        return (self.kind, *np.round(np.asarray(self.position, float), 9))

    def cone(self):
        """(unit axis, half-angle in radians) of a cone holding every lit direction, or None
        (every direction)."""
        return None

    def reaches(self, vertices: np.ndarray) -> bool:
        """Whether some point of the convex hull of ``vertices`` (N x 3) receives light."""
        cone = self.cone()
        return bool(np.any(self.intensity > 0)) and (
            cone is None or cone_meets_hull(self.position, *cone, vertices))

    def passes(self) -> list:
        """The lights whose epipolar passes sum to this one's in-scatter: itself (a light with
        a coloured texture: one grey pass per channel)."""
        return [self]

    @classmethod
    def from_params(cls, id: str, params) -> PointLight:
        """From the emitter's ``mi.traverse`` parameters."""
        return cls(id, read_vector(params["position"]), read_vector(params["intensity.value"]))
