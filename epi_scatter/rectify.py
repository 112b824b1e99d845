"""Step 2: epipolar rectification of the shadow map into ``B[slice, gamma]`` (DESIGN.md §1).

For the light ray (alpha_i, gamma_j), gamma_j = (j + 0.5) * dgamma, whose first hit lies at
distance r from L: ``B = atan2(r sin(gamma), D - r cos(gamma))``, the view angle under which the
camera sees that occluder (+inf: no hit). A medium point (alpha, beta, gamma) is lit iff
``beta < B``. Spot lights: ``weight[slice, gamma]`` is the falloff of the light ray; where it
is 0 the ray carries no light and ``B = -inf``.
Modes: ``"trace"`` traces the rectified light rays, ``"resample"`` looks the distance up in a
shadow map (nearest texel), as the report does. With no source (a scene without shapes)
nothing is hit: ``B = +inf``.

Trace mode with ``step`` > 1 (``trace_adaptive``): every ``step``-th light ray of a slice is
traced (and one past the last). An interval between two traced rays that hit the same planar
primitive (a triangle of a mesh, a rectangle, a disk; not a sphere or cylinder) at distances
within ``CHORD_TOLERANCE`` of each other (or that both miss) gives the rays inside it the
distance to the chord of the two hits in the slice plane, ``1/r(g) = (sin(g1 - g) / r0 +
sin(g - g0) / r1) / sin(g1 - g0)`` (exact for a planar primitive: in polar coordinates about L
a line has ``1/r = A cos g + B sin g``); any other interval (an edge, two shapes, a hit and a
miss) has its middle ray traced and is split in two, down to single samples. An occluder that
lies wholly between two traced rays which both hit one primitive behind it (narrower than
``step`` samples, seen from the light) is missed; ``step`` = 1 traces them all.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from .depth import spot_weight
from .epipolar import Frame, Slices, light_direction
from .scene import vec3
from .shadow_map import ShadowMap, trace_distance


CHORD_TOLERANCE = 0.05   # trace_adaptive: |r0 - r1| <= this x min(r0, r1) for a chord
PLANAR = {int(mi.ShapeType.Mesh), int(mi.ShapeType.Rectangle), int(mi.ShapeType.Disk)}


@dataclass
class Rectified:
    """Rectified map, flattened row-major ``[slice, gamma]``."""
    B: mi.Float
    weight: mi.Float | None    # spot falloff per entry; None for a point light
    n_slices: int
    n_gamma: int
    dgamma: float              # radians per gamma sample
    traced: int = 0            # light rays traced (trace mode)


def _ray(frame: Frame, slices: Slices, dgamma: float, row, j):
    """(direction, gamma) of the light ray of slice ``row``, gamma sample ``j``."""
    alpha = slices.alpha0 + (mi.Float(row) + 0.5) * slices.dalpha
    gamma = (mi.Float(j) + 0.5) * dgamma
    return light_direction(frame, alpha, gamma), gamma


def light_rays(frame: Frame, slices: Slices, n_gamma: int, gamma_range: float):
    """Directions of the rectified light rays and their gamma, flattened ``[slice, gamma]``."""
    idx = dr.arange(mi.UInt32, slices.count * n_gamma)
    return _ray(frame, slices, gamma_range / n_gamma, idx // n_gamma, idx % n_gamma)


def _before_limit(gamma_limit: mi.Float | None, row, gamma, dgamma: float):
    """The light rays whose cell starts before their slice's ``gamma_limit`` (all: None)."""
    if gamma_limit is None:
        return mi.Bool(True)
    return gamma - 0.5 * dgamma < dr.gather(mi.Float, gamma_limit, row)


def trace_adaptive(scene: mi.Scene, frame: Frame, slices: Slices, n_gamma: int,
                   gamma_range: float, step: int, gamma_limit: mi.Float | None = None):
    """(B, traced): ``occluder_angle`` of every rectified light ray (flattened ``[slice,
    gamma]``; +inf: no hit, or beyond ``gamma_limit``) with the rays ``j = 0, step, ...,
    n_gamma`` of each slice traced (``j = n_gamma`` lies one past the end), the intervals
    between them split where no chord may stand (module docstring); the number of rays traced.

    The traced rays' hits are kept per ``[slice, j]``, ``j <= n_gamma``. On a chord of length
    ``h = L dgamma``, the ray at ``x = (j - j0) dgamma`` has ``1/r = w0(x) / r0 + w1(x) / r1``,
    ``w0 = cos x - sin x cot h``, ``w1 = sin x / sin h``, and ``B = atan2(sin g, D / r - cos g)``
    (the arguments of ``occluder_angle`` times 1/r > 0)."""
    n, S, dg = n_gamma, slices.count, gamma_range / n_gamma
    step, w = min(step, n), n + 1
    flat = mi.Bool([int(x.shape_type()) in PLANAR for x in scene.shapes()])
    jg = (np.arange(n + 1) + 0.5) * dg
    sin_g, cos_g = (mi.Float(f(jg).astype(np.float32)) for f in (np.sin, np.cos))
    B = dr.empty(mi.Float, S * n)                  # every entry is traced or on a chord
    r, planar = dr.empty(mi.Float, S * w), dr.empty(mi.Bool, S * w)
    shape, prim = dr.empty(mi.UInt32, S * w), dr.empty(mi.UInt32, S * w)

    def trace(cell, coherent):
        """Trace the light rays of ``cell`` (positions in ``[slice, j]``) into the arrays."""
        row, j = cell // w, cell % w
        d, gamma = _ray(frame, slices, dg, row, j)
        active = _before_limit(gamma_limit, row, gamma, dg)
        pi = scene.ray_intersect_preliminary(mi.Ray3f(vec3(frame.L, mi.Point3f), d),
                                             coherent=coherent, active=active)
        hit = pi.is_valid()
        t = dr.select(hit, pi.t, dr.inf)
        dr.scatter(r, t, cell)
        dr.scatter(shape, dr.select(hit, pi.shape_index, 0xFFFFFFFF), cell)
        dr.scatter(prim, dr.select(hit, pi.prim_index, 0), cell)
        known = hit & (pi.shape_index < len(scene.shapes()))     # an instance: no chord
        dr.scatter(planar, ~hit | dr.gather(mi.Bool, flat, pi.shape_index, known), cell)
        dr.scatter(B, _angle(frame, t, dr.gather(mi.Float, sin_g, j),
                             dr.gather(mi.Float, cos_g, j)), row * n + j, j < n)
        dr.eval(r, shape, prim, planar, B)
        return int(dr.count(active)[0])

    k = n // step
    c = dr.arange(mi.UInt32, S * (k + 1))
    traced = trace((c // (k + 1)) * w + (c % (k + 1)) * step, True)   # a gamma fan per slice
    start = dr.arange(mi.UInt32, S * k)
    start = (start // k) * w + (start % k) * step  # intervals [start, start + L]
    L = step
    while L > 1:
        r0, r1 = dr.gather(mi.Float, r, start), dr.gather(mi.Float, r, start + L)
        chord = (dr.gather(mi.Bool, planar, start)
                 & (dr.gather(mi.UInt32, shape, start) == dr.gather(mi.UInt32, shape, start + L))
                 & (dr.gather(mi.UInt32, prim, start) == dr.gather(mi.UInt32, prim, start + L))
                 & ((dr.abs(r0 - r1) <= CHORD_TOLERANCE * dr.minimum(r0, r1)) | (r0 == r1)))
        dr.eval(r0, r1, chord)
        on, split = dr.compress(chord), dr.gather(mi.UInt32, start, dr.compress(~chord))
        if dr.width(on):                           # the rays [j0, j0 + L) of each chord
            s0 = dr.gather(mi.UInt32, start, on)
            inv0, inv1 = (dr.rcp(dr.gather(mi.Float, v, on)) for v in (r0, r1))
            j0 = s0 % w
            sin0, cos0 = dr.gather(mi.Float, sin_g, j0), dr.gather(mi.Float, cos_g, j0)
            first = (s0 // w) * n + j0             # a multiple of L: L / 4 (or one) packets
            h, angles = L * dg, []
            for o in range(L):                     # o = 0 repeats the traced ray's B
                x = o * dg
                inv = (math.cos(x) - math.sin(x) / math.tan(h)) * inv0 + (
                    math.sin(x) / math.sin(h)) * inv1
                angles.append(dr.select(inv > 0, dr.atan2(
                    sin0 * math.cos(x) + cos0 * math.sin(x),              # g = g0 + x
                    frame.D * inv - (cos0 * math.cos(x) - sin0 * math.sin(x))), dr.inf))
            size = min(L, 4)
            packet = mi.Array4f if size == 4 else mi.Array2f
            for p in range(0, L, size):
                dr.scatter(B, packet(*angles[p:p + size]), (first + p) // size)
            dr.eval(B)
        if not dr.width(split):
            break
        L //= 2
        traced += trace(split + L, False)          # scattered rays: incoherent
        half = dr.arange(mi.UInt32, 2 * dr.width(split))
        start = dr.gather(mi.UInt32, split, half // 2) + (half % 2) * L   # the two halves
    return B, traced


def _angle(frame: Frame, r, sin_g, cos_g):
    """``occluder_angle`` from sin and cos of gamma."""
    finite = dr.isfinite(r)
    rr = dr.select(finite, r, 0.0)
    B = dr.select(finite, dr.atan2(rr * sin_g, frame.D - rr * cos_g), dr.inf)
    return dr.select(dr.isnan(r), dr.nan, B)


def occluder_angle(frame: Frame, r, gamma):
    """B = atan2(r sin(gamma), D - r cos(gamma)) for a first hit at distance r (inf: none; a
    NaN distance stays NaN, for ``minmax.corrupt_slices`` to report)."""
    return _angle(frame, r, dr.sin(gamma), dr.cos(gamma))


def rectify(frame: Frame, slices: Slices, n_gamma: int, gamma_range: float, light,
            source: mi.Scene | ShadowMap | None, gamma_limit: mi.Float | None = None,
            step: int = 1) -> Rectified:
    """B (and the spot weight) for every slice and gamma sample, from ``source``.

    ``source`` is the scene (mode "trace"), a ShadowMap (mode "resample") or None (no occluder).
    ``gamma_limit`` (per slice, radians): samples whose cell starts beyond it are not traced
    (``B = +inf``); no view ray of the slice reaches them. ``step`` (trace mode): every
    ``step``-th light ray traced, chords between (``trace_adaptive``); 1: every one traced.
    """
    d, gamma = light_rays(frame, slices, n_gamma, gamma_range)
    traced = 0
    if source is None:
        B = dr.full(mi.Float, dr.inf, dr.width(gamma))
    elif isinstance(source, ShadowMap):
        B = occluder_angle(frame, source.lookup(d), gamma)
    elif step > 1:
        B, traced = trace_adaptive(source, frame, slices, n_gamma, gamma_range, step, gamma_limit)
    else:
        active = _before_limit(gamma_limit, dr.arange(mi.UInt32, dr.width(gamma)) // n_gamma,
                               gamma, gamma_range / n_gamma)
        r = trace_distance(source, frame.L, d, active, coherent=True)   # a gamma fan per slice
        B = occluder_angle(frame, r, gamma)
        traced = int(dr.count(active)[0]) if gamma_limit is not None else dr.width(gamma)
    weight = None
    if light.kind == "spot":
        weight = spot_weight(light, d)
        B = dr.select(weight > 0, B, -dr.inf)
        dr.eval(B, weight)
    else:
        dr.eval(B)
    return Rectified(B, weight, slices.count, n_gamma, gamma_range / n_gamma, traced)
