"""Step 2: epipolar rectification of the shadow map into ``B[slice, gamma]`` (DESIGN.md §1).

For the light ray (alpha_i, gamma_j), gamma_j = (j + 0.5) * dgamma, whose first hit lies at
distance r from L: ``B = atan2(r sin(gamma), D - r cos(gamma))``, the view angle under which the
camera sees that occluder (+inf: no hit). A medium point (alpha, beta, gamma) is lit iff
``beta < B``. Spot lights: ``weight[slice, gamma]`` is the falloff of the light ray; where it
is 0 the ray carries no light and ``B = -inf``.
Modes: ``"trace"`` traces each rectified light ray (exact), ``"resample"`` looks the distance
up in a shadow map (nearest texel), as the report does. With no source (a scene without
shapes) nothing is hit: ``B = +inf``.
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from .depth import spot_weight
from .epipolar import Frame, Slices, light_direction
from .shadow_map import ShadowMap, trace_distance


@dataclass
class Rectified:
    """Rectified map, flattened row-major ``[slice, gamma]``."""
    B: mi.Float
    weight: mi.Float | None    # spot falloff per entry; None for a point light
    n_slices: int
    n_gamma: int
    dgamma: float              # radians per gamma sample


def light_rays(frame: Frame, slices: Slices, n_gamma: int, gamma_range: float):
    """Directions of the rectified light rays and their gamma, flattened ``[slice, gamma]``."""
    idx = dr.arange(mi.UInt32, slices.count * n_gamma)
    dgamma = gamma_range / n_gamma
    alpha = slices.alpha0 + (mi.Float(idx // n_gamma) + 0.5) * slices.dalpha
    gamma = (mi.Float(idx % n_gamma) + 0.5) * dgamma
    return light_direction(frame, alpha, gamma), gamma


def occluder_angle(frame: Frame, r, gamma):
    """B = atan2(r sin(gamma), D - r cos(gamma)) for a first hit at distance r (inf: none; a
    NaN distance stays NaN, for ``minmax.corrupt_slices`` to report)."""
    finite = dr.isfinite(r)
    rr = dr.select(finite, r, 0.0)
    B = dr.select(finite, dr.atan2(rr * dr.sin(gamma), frame.D - rr * dr.cos(gamma)), dr.inf)
    return dr.select(dr.isnan(r), dr.nan, B)


def rectify(frame: Frame, slices: Slices, n_gamma: int, gamma_range: float, light,
            source: mi.Scene | ShadowMap | None, gamma_limit: mi.Float | None = None) -> Rectified:
    """B (and the spot weight) for every slice and gamma sample, from ``source``.

    ``source`` is the scene (mode "trace"), a ShadowMap (mode "resample") or None (no occluder).
    ``gamma_limit`` (per slice, radians): samples whose cell starts beyond it are not traced
    (``B = +inf``); no view ray of the slice reaches them.
    """
    d, gamma = light_rays(frame, slices, n_gamma, gamma_range)
    if source is None:
        r = dr.full(mi.Float, dr.inf, dr.width(gamma))
    elif isinstance(source, ShadowMap):
        r = source.lookup(d)
    else:
        active = True
        if gamma_limit is not None:
            row = dr.arange(mi.UInt32, dr.width(gamma)) // n_gamma
            active = gamma - 0.5 * (gamma_range / n_gamma) < dr.gather(mi.Float, gamma_limit, row)
        r = trace_distance(source, frame.L, d, active, coherent=True)   # a gamma fan per slice
    B = occluder_angle(frame, r, gamma)
    weight = None
    if light.kind == "spot":
        weight = spot_weight(light, d)
        B = dr.select(weight > 0, B, -dr.inf)
        dr.eval(B, weight)
    else:
        dr.eval(B)
    return Rectified(B, weight, slices.count, n_gamma, gamma_range / n_gamma)
