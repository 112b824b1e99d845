"""Point light: radiant intensity ``I`` (RGB, W/sr) from ``position``; ``I / d^2`` at distance d."""
from __future__ import annotations

from dataclasses import dataclass

import mitsuba as mi
import numpy as np

from ..scene import read_vector


@dataclass(frozen=True)
class PointLight:
    """Isotropic point light (Mitsuba ``point``)."""
    id: str
    position: np.ndarray    # (3,) world units
    intensity: np.ndarray   # (3,) W/sr
    kind = "point"
    weighted = False        # no weight per light ray (``weight`` is 1)

    def weight(self, direction: mi.Vector3f):
        """Weight of the unit directions leaving the light: 1."""
        return mi.Float(1.0)

    def falloff(self, cos_theta):
        """numpy twin of ``weight``, as a function of the cosine to an axis: 1."""
        return np.ones_like(np.asarray(cos_theta, dtype=np.float64))

    def key(self) -> tuple:
        """What the light's shadow map depends on (``FrameCache``)."""
        return (self.kind, *np.round(np.asarray(self.position, float), 9))

    def reaches(self, vertices: np.ndarray) -> bool:
        """Whether some point of the convex hull of ``vertices`` (N x 3) receives light."""
        return bool(np.any(self.intensity > 0))

    @classmethod
    def from_params(cls, id: str, params) -> PointLight:
        """From the emitter's ``mi.traverse`` parameters."""
        return cls(id, read_vector(params["position"]), read_vector(params["intensity.value"]))
