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
traced (and the last); between two traced rays that hit the same planar primitive (a triangle
of a mesh, a rectangle, a disk; not a sphere or cylinder) at distances within
``CHORD_TOLERANCE`` of each other (or both miss), the others take the distance to the chord of
the two hits in the slice plane, ``1/r(g) = (sin(g1 - g) / r0 + sin(g - g0) / r1) /
sin(g1 - g0)`` (exact for a planar triangle: in polar coordinates about L a line has
``1/r = A cos g + B sin g``); elsewhere (an edge, two shapes, a hit and a miss) they are traced
too. An occluder that lies wholly between two traced rays which both hit one triangle behind it
(narrower than ``step`` samples, seen from the light) is missed; ``step`` = 1 traces them all.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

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


def trace_adaptive(scene: mi.Scene, frame: Frame, slices: Slices, n_gamma: int,
                   gamma_range: float, step: int, gamma_limit: mi.Float | None = None):
    """(B, traced): ``occluder_angle`` of every rectified light ray (flattened ``[slice,
    gamma]``; +inf: no hit, or beyond ``gamma_limit``) with the rays ``j = 0, step, ...,
    n_gamma`` of each slice traced (``j = n_gamma`` lies one sample past the end) and the others
    from chords where they may be (module docstring); the number of rays traced.

    On a chord, with ``x = (j - j0) dgamma`` and ``h = step dgamma``: ``1/r = (cos x - sin x
    cot h) / r0 + sin x / (r1 sin h)``, and ``B = atan2(sin g, D / r - cos g)`` (the arguments of
    ``occluder_angle`` times 1/r > 0), ``g = g0 + x`` by the angle-sum formulas."""
    n, S, dg = n_gamma, slices.count, gamma_range / n_gamma
    step = min(step, n)
    m = n // step + 1                              # traced per slice

    def within(row, gamma):                        # the cell starts before the slice's limit
        if gamma_limit is None:
            return mi.Bool(True)
        return gamma - 0.5 * dg < dr.gather(mi.Float, gamma_limit, row)

    flat = mi.Bool([int(x.shape_type()) in PLANAR for x in scene.shapes()])

    def trace(row, j):
        d, gamma = _ray(frame, slices, dg, row, j)
        active = within(row, gamma)
        pi = scene.ray_intersect_preliminary(mi.Ray3f(vec3(frame.L, mi.Point3f), d),
                                             coherent=True, active=active)
        hit = pi.is_valid()
        planar = ~hit | dr.gather(mi.Bool, flat, pi.shape_index, hit)
        return (dr.select(hit, pi.t, dr.inf), dr.select(hit, pi.shape_index, 0xFFFFFFFF),
                dr.select(hit, pi.prim_index, 0), planar, active)

    cidx = dr.arange(mi.UInt32, S * m)
    cr, cshape, cprim, cflat, cactive = trace(cidx // m, (cidx % m) * step)
    dr.eval(cr, cshape, cprim, cflat, cactive)
    # Per interval [c, c + 1]: (1/r0, 1/r1, or -1 where no chord may stand, sin g0, cos g0).
    c = dr.arange(mi.UInt32, S * m - 1)
    r0, r1 = dr.gather(mi.Float, cr, c), dr.gather(mi.Float, cr, c + 1)
    chord = (dr.gather(mi.Bool, cflat, c)
             & (dr.gather(mi.UInt32, cshape, c) == dr.gather(mi.UInt32, cshape, c + 1))
             & (dr.gather(mi.UInt32, cprim, c) == dr.gather(mi.UInt32, cprim, c + 1))
             & ((dr.abs(r0 - r1) <= CHORD_TOLERANCE * dr.minimum(r0, r1)) | (r0 == r1)))
    g0 = (mi.Float((c % m) * step) + 0.5) * dg
    interval = dr.empty(mi.Float, 4 * (S * m - 1))
    dr.scatter(interval, mi.Array4f(dr.rcp(r0), dr.select(chord, dr.rcp(r1), -1.0),
                                    dr.sin(g0), dr.cos(g0)), c)
    dr.eval(interval)
    idx = dr.arange(mi.UInt32, S * n)
    row, j = idx // n, idx % n
    off = j % step
    inv0, inv1, s0, c0 = dr.gather(mi.Array4f, interval, row * m + j // step)
    x = mi.Float(off) * dg
    x2 = x * x
    sin_x = x * (1.0 - x2 * (1.0 / 6.0 - x2 / 120.0))       # |x| < 0.8: error < 1e-7
    cos_x = 1.0 - x2 * (0.5 - x2 * (1.0 / 24.0 - x2 / 720.0))
    h = step * dg
    inv = inv0 * (cos_x - sin_x / math.tan(h)) + dr.maximum(inv1, 0.0) * sin_x / math.sin(h)
    inv = dr.select(off == 0, inv0, inv)
    sin_g, cos_g = s0 * cos_x + c0 * sin_x, c0 * cos_x - s0 * sin_x
    inside = within(row, (mi.Float(j) + 0.5) * dg)
    B = dr.select(inside & (inv > 0), dr.atan2(sin_g, frame.D * inv - cos_g), dr.inf)
    need = (off != 0) & (inv1 < 0) & inside
    dr.eval(B, need)                               # one kernel
    todo = dr.compress(need)
    if dr.width(todo):
        jt = todo % n
        _, gt = _ray(frame, slices, dg, todo // n, jt)
        dr.scatter(B, occluder_angle(frame, trace(todo // n, jt)[0], gt), todo)
    return B, int(dr.count(cactive)[0]) + dr.width(todo)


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
        active = True
        if gamma_limit is not None:
            row = dr.arange(mi.UInt32, dr.width(gamma)) // n_gamma
            active = gamma - 0.5 * (gamma_range / n_gamma) < dr.gather(mi.Float, gamma_limit, row)
        r = trace_distance(source, frame.L, d, active, coherent=True)   # a gamma fan per slice
        B = occluder_angle(frame, r, gamma)
        traced = dr.width(gamma) if active is True else int(dr.count(active)[0])
    weight = None
    if light.kind == "spot":
        weight = spot_weight(light, d)
        B = dr.select(weight > 0, B, -dr.inf)
        dr.eval(B, weight)
    else:
        dr.eval(B)
    return Rectified(B, weight, slices.count, n_gamma, gamma_range / n_gamma, traced)
