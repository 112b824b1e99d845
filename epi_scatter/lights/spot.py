"""Spot light (Mitsuba 3.9 ``spot``): ``I / d^2 * w(theta)``, the falloff
``w = clamp((cutoff - theta) / (cutoff - beam_width), 0, 1)`` linear in the angle ``theta``
from the axis (the light's local +z); angles in radians."""
from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ..scene import read_matrix, read_vector, vec3
from .point import PointLight


@dataclass(frozen=True)
class SpotLight(PointLight):
    """Spot light; ``weight`` is the falloff of each direction leaving the light."""
    axis: np.ndarray | None = None
    cutoff: float = math.pi
    beam_width: float = math.pi
    kind = "spot"
    weighted = True

    def weight(self, direction: mi.Vector3f):
        theta = dr.acos(dr.clip(dr.dot(direction, vec3(self.axis)), -1.0, 1.0))
        return dr.clip((self.cutoff - theta) / (self.cutoff - self.beam_width), 0.0, 1.0)

    def falloff(self, cos_theta):
        theta = np.arccos(np.clip(cos_theta, -1.0, 1.0))
        return np.clip((self.cutoff - theta) / (self.cutoff - self.beam_width), 0.0, 1.0)

    def key(self) -> tuple:
        return (*super().key(), *np.round(self.axis, 9), self.cutoff, self.beam_width)

    def cone(self):
        return self.axis, self.cutoff

    @classmethod
    def from_params(cls, id: str, params) -> SpotLight:
        m = read_matrix(params["to_world"])
        cutoff = math.radians(float(params["cutoff_angle"][0]))
        beam = min(math.radians(float(params["beam_width"][0])), cutoff * (1 - 1e-6))
        return cls(id, m[:3, 3].copy(), read_vector(params["intensity.value"])
                   * float(read_vector(params["texture.value"])[0]),
                   m[:3, 2] / np.linalg.norm(m[:3, 2]), cutoff, beam)
