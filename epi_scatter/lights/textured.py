"""Lights whose intensity varies with direction through a Mitsuba texture: a ``spot`` with a
``texture`` (a gobo) and the ``projector``. Their radiant intensity ``I(d)`` (RGB, W/sr) in the
direction ``d`` is evaluated by the emitter itself, ``sample_direction`` from the point
``L + d`` (spec = I(d) / 1^2): texture lookup and filtering, falloff, scale and the projector's
``pi E(uv) / cos^3`` exactly as Mitsuba defines them. ``I(d)`` is the weight of the light ray
``d``, constant along it, so it belongs with the light ray in the rectified map.

The spec comes back divided by Mitsuba's float32 ``|L + d - L|^2``, which is 1 only to a few
ulps (``L + d`` is rounded): one texel's light rays would differ in their last bits (900 came
back as 899.9996 ... 900.0004), every leaf would be a change of weight and the min-max walk
would descend to each. ``I(d)`` is therefore rounded to ``SNAP_BITS`` mantissa bits (relative
error <= 2^-(SNAP_BITS + 1), 1.2e-4), which makes one texel one value.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import drjit as dr
import mitsuba as mi
import numpy as np

from ..scene import read_matrix, vec3
from .point import PointLight

SCAN = 256   # directions per angle of the scan that bounds the lit cone and tells grey from colour
GREY_TOL = 1e-6   # relative: channels closer than this everywhere make a grey texture
SNAP_BITS = 12    # mantissa bits of float32 (of 23) that I(d) keeps


def snap(x):
    """``x`` (mi.Float or mi.Color3f, finite, >= 0) rounded to ``SNAP_BITS`` mantissa bits,
    to nearest (ties up): the bit pattern plus half the dropped unit, the dropped bits
    cleared (a carry into the exponent gives the next power of two)."""
    drop = 23 - SNAP_BITS
    bits = dr.reinterpret_array(mi.UInt32 if isinstance(x, mi.Float) else mi.Array3u, x)
    bits = (bits + (1 << (drop - 1))) & (0xFFFFFFFF ^ ((1 << drop) - 1))
    return dr.reinterpret_array(type(x), bits)


@dataclass(frozen=True)
class TexturedLight(PointLight):
    """A textured spot or a projector (``kind``). ``intensity`` is 1 (the weight carries
    I(d)); a channel view (``channel``: 0, 1, 2, see ``passes``) weighs by that channel of
    I(d) and has ``intensity`` 1 in that channel only."""
    kind: str = "spot"
    emitter: object = None          # the mitsuba Emitter
    axis: np.ndarray | None = None  # the emitter's local +z
    half_angle: float = math.pi     # every lit direction is within it of the axis
    grey: bool = True               # the three channels of I(d) are equal everywhere
    channel: int | None = None
    weighted = True
    weight_edges = True

    def weight(self, direction: mi.Vector3f):
        """I(d), ``snap``ped (mi.Color3f; its ``channel`` as mi.Float for a channel view)."""
        it = dr.zeros(mi.Interaction3f, dr.width(direction))
        it.p = vec3(self.position, mi.Point3f) + direction
        spec = snap(mi.Color3f(self.emitter.sample_direction(it, mi.Point2f(0.5), True)[1]))
        return spec if self.channel is None else spec[self.channel]

    def falloff(self, cos_theta):
        raise TypeError(f"light '{self.id}': a textured light has no falloff of the angle "
                        "alone; its weight(direction) is evaluated by Mitsuba")

    def key(self) -> tuple:
        return (self.kind, *np.round(np.asarray(self.position, float), 9),
                *np.round(self.axis, 9), id(self.emitter), self.channel)

    def cone(self):
        return self.axis, self.half_angle

    def passes(self) -> list:
        if self.grey:
            return [replace(self, channel=0)]
        return [replace(self, channel=c, intensity=np.eye(3)[c]) for c in range(3)]

    @classmethod
    def from_emitter(cls, id: str, kind: str, emitter, params) -> TexturedLight:
        """Position and axis from ``to_world``; the lit cone and greyness from a scan of
        ``I(d)`` over ``SCAN x SCAN`` directions (the cone widened by one step of it)."""
        m = read_matrix(params["to_world"])
        light = cls(id, m[:3, 3].copy(), np.ones(3), kind, emitter,
                    m[:3, 2] / np.linalg.norm(m[:3, 2]))
        theta = (np.arange(SCAN) + 0.5) * math.pi / SCAN
        phi = np.arange(SCAN) * 2 * math.pi / SCAN
        t, p = (a.ravel() for a in np.meshgrid(theta, phi))
        x, y = (m[:3, 0] / np.linalg.norm(m[:3, 0]), m[:3, 1] / np.linalg.norm(m[:3, 1]))
        d = (np.outer(np.sin(t) * np.cos(p), x) + np.outer(np.sin(t) * np.sin(p), y)
             + np.outer(np.cos(t), light.axis))
        spec = np.asarray(light.weight(mi.Vector3f(*(mi.Float(c) for c in d.T.astype(
            np.float32))))).T
        lit = np.any(spec > 0, axis=1)
        if not np.any(lit):
            return replace(light, intensity=np.zeros(3), half_angle=0.0)
        scale = float(np.max(spec))
        grey = bool(np.all(np.abs(spec - spec[:, :1]) <= GREY_TOL * scale))
        return replace(light, half_angle=min(float(t[lit].max()) + math.pi / SCAN, math.pi),
                       grey=grey)
