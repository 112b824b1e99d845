"""Step 2: epipolar rectification of the shadow map into ``B[slice, gamma]`` (docs/design.md §1).

For the light ray (alpha_i, gamma_j), gamma_j = (j + 0.5) * dgamma, whose first hit lies at
distance r from L: ``B = atan2(r sin(gamma), D - r cos(gamma))``, the view angle under which the
camera sees that occluder (+inf: no hit). A medium point (alpha, beta, gamma) is lit iff
``beta < B``. Spot lights: ``weight[slice, gamma]`` is the falloff of the light ray; where it
is 0 the ray carries no light and ``B = -inf``.
Modes: ``"trace"`` traces the rectified light rays, ``"resample"`` looks the distance up in a
shadow map (nearest texel), as the report does. With no source (a scene without shapes)
nothing is hit: ``B = +inf``.

Trace mode with ``step`` > 1 (``trace_adaptive``): a first fan traces every ``COARSE``-th
light ray of a slice (and one past the last). An interval between two of them is a chord when
both rays hit one rectangle or disk and the interval's wedge meets no other shape's bounding
box, or both miss and it meets none (``free_intervals``; exact: nothing else can be hit in it).
In the other intervals every ``step``-th light ray is traced. An interval between two traced
rays that hit the same planar primitive (a triangle of a mesh, a rectangle, a disk; not a
sphere or cylinder) at distances within ``CHORD_TOLERANCE`` of each other gives the rays
inside it the distance to the chord of the two hits in the slice plane, ``1/r(g) = (sin(g1 - g) / r0 +
sin(g - g0) / r1) / sin(g1 - g0)`` (exact for a planar primitive: in polar coordinates about L
a line has ``1/r = A cos g + B sin g``; two misses leave them at +inf); any other interval (an edge, two shapes, a hit and a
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

from .epipolar import Frame, Slices, light_direction
from .scene import corners, divide, opaque, vec3
from .shadow_map import ShadowMap, trace_distance


CHORD_TOLERANCE = 0.05   # trace_adaptive: |r0 - r1| <= this x min(r0, r1) for a chord
PLANAR = {int(mi.ShapeType.Mesh), int(mi.ShapeType.Rectangle), int(mi.ShapeType.Disk)}
SINGLE_PLANE = {int(mi.ShapeType.Rectangle), int(mi.ShapeType.Disk)}   # one convex plane each
COARSE = 64              # trace_adaptive: samples between the rays of the first fan
NO_SHAPE = 0xFFFFFFFF    # shape index of a miss


@dataclass
class Rectified:
    """Rectified map, flattened row-major ``[slice, gamma]``."""
    B: mi.Float
    weight: mi.Float | None    # the light's weight per entry (spot falloff, texture); None: 1
    n_slices: int
    n_gamma: int
    dgamma: float              # radians per gamma sample
    traced: int = 0            # light rays traced (trace mode)
    weight_edges: bool = False  # the weight has edges (a texture), not only a smooth falloff
    open_end: bool = False     # every light ray beyond the map misses every shape: lit


def _ray(frame: Frame, slices: Slices, dgamma: float, row, j):
    """(direction, gamma) of the light ray of slice ``row``, gamma sample ``j``."""
    alpha = slices.alpha(row)
    gamma = (mi.Float(j) + 0.5) * opaque(dgamma)
    return light_direction(frame, alpha, gamma), gamma


def light_rays(frame: Frame, slices: Slices, n_gamma: int, gamma_range: float):
    """Directions of the rectified light rays and their gamma, flattened ``[slice, gamma]``."""
    idx = dr.arange(mi.UInt32, slices.count * n_gamma)
    return _ray(frame, slices, gamma_range / n_gamma, idx // n_gamma, idx % n_gamma)


def _before_limit(gamma_limit: mi.Float | None, row, gamma, dgamma: float):
    """The light rays whose cell starts before their slice's ``gamma_limit`` (all: None)."""
    if gamma_limit is None:
        return mi.Bool(True)
    return gamma - opaque(0.5 * dgamma) < dr.gather(mi.Float, gamma_limit, row)


def _of_kind(scene: mi.Scene, kinds) -> mi.Bool:
    """Per shape of ``scene``: whether its ``shape_type`` is one of ``kinds``."""
    return mi.Bool([int(x.shape_type()) in kinds for x in scene.shapes()])


def _shape_slice(shapes: int, count: int):
    """(shape m, slice i) of the pairs ``m * count + i`` (``scene.divide``)."""
    return divide(dr.arange(mi.UInt32, shapes * count), count, shapes * count)


def shapes_gamma(scene: mi.Scene, frame: Frame) -> float:
    """The largest gamma at which a light ray can meet a shape: the largest angle at L
    between the camera and a corner of the scene's bounding box (grown by 1e-5 of its
    diagonal). Below pi / 2 the box lies in the cone of that half-angle about L -> C (the cone
    is convex and holds the corners); else, or with L in the box or no shape, pi."""
    box = scene.bbox()
    if not scene.shapes() or not box.valid():
        return math.pi
    lo, hi = (np.asarray(v, np.float64) for v in (box.min, box.max))
    grow = 1e-5 * np.linalg.norm(hi - lo) + 1e-6
    lo, hi = lo - grow, hi + grow
    if np.all((frame.L >= lo) & (frame.L <= hi)):
        return math.pi
    p = corners(lo, hi) - frame.L
    cos = (p @ -frame.a) / np.linalg.norm(p, axis=1)
    gamma = float(np.arccos(np.clip(cos, -1.0, 1.0)).max())
    return gamma if gamma < 0.5 * math.pi else math.pi


def shape_gammas(scene: mi.Scene, frame: Frame, slices: Slices):
    """``(lo, hi)`` per shape m and slice i (flattened ``m * S + i``, radians): the range of
    gamma where the slice's half-plane meets the shape's bounding box (grown by 1e-5 of its
    diagonal, so that a flat one has an inside); ``lo > hi``: it does not. The box's section
    is the convex hull of the points where the plane cuts its 12 edges; gamma of a point p of
    the plane is ``atan2((p - L).e, -(p - L).a)`` over the half ``(p - L).e >= 0``, and where
    the box meets the axis line, which every slice plane holds (a slab test), the range
    reaches gamma = 0 (the crossing lies towards the camera) or pi."""
    shapes = scene.shapes()
    lo, hi = (np.array([np.ravel(np.asarray(getattr(x.bbox(), k), np.float64)) for x in shapes])
              for k in ("min", "max"))
    grow = 1e-5 * np.linalg.norm(hi - lo, axis=1, keepdims=True) + 1e-6
    lo, hi = lo - grow - frame.L, hi + grow - frame.L
    m, i = _shape_slice(len(shapes), slices.count)
    alpha = slices.alpha(i)
    ca, sa = dr.cos(alpha), dr.sin(alpha)
    e = ca * vec3(frame.e1) + sa * vec3(frame.e2)
    normal = ca * vec3(np.cross(frame.a, frame.e1)) + sa * vec3(np.cross(frame.a, frame.e2))
    box = [[dr.gather(mi.Float, mi.Float(v[:, c].astype(np.float32)), m) for c in range(3)]
           for v in (lo, hi)]
    corner = [mi.Vector3f(*(box[(q >> c) & 1][c] for c in range(3))) for q in range(8)]
    side = [dr.dot(c, normal) for c in corner]
    g_lo, g_hi = mi.Float(dr.inf), mi.Float(-dr.inf)   # over the cuts of the 12 edges
    for q in range(8):
        for bit in (1, 2, 4):
            if q & bit:
                continue
            s0, s1 = side[q], side[q | bit]
            cut = (s0 * s1 <= 0) & (s0 != s1)
            t = s0 / dr.select(cut, s0 - s1, 1.0)
            p = corner[q] + t * (corner[q | bit] - corner[q])
            y = dr.dot(p, e)
            g = dr.atan2(y, -dr.dot(p, vec3(frame.a)))
            on = cut & (y >= 0)
            g_lo = dr.select(on, dr.minimum(g_lo, g), g_lo)
            g_hi = dr.select(on, dr.maximum(g_hi, g), g_hi)
    # The axis line L + t a crosses the box for t in [t0, t1] (the slab test): each section
    # then reaches gamma = 0 (t <= 0: towards the camera) or pi.
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = lo / frame.a, hi / frame.a           # lo, hi are relative to L
    inside = (lo <= 0) & (hi >= 0)                    # the slabs of axes with a = 0
    t0 = np.max(np.where(frame.a != 0, np.minimum(ta, tb), -np.inf), axis=1)
    t1 = np.min(np.where(frame.a != 0, np.maximum(ta, tb), np.inf), axis=1)
    meets = (t0 <= t1) & np.all(inside | (frame.a != 0), axis=1)
    near = dr.gather(mi.Bool, mi.Bool(meets & (t0 <= 0)), m)
    far = dr.gather(mi.Bool, mi.Bool(meets & (t1 >= 0)), m)
    return dr.select(near, 0.0, g_lo), dr.select(far, dr.pi, g_hi)


def free_intervals(scene: mi.Scene, frame: Frame, slices: Slices, dgamma: float, length: int,
                   count: int):
    """Per slice i and interval c of ``length`` samples (flattened ``i * count + c``; light
    rays ``j = c length ... (c + 1) length``): (one, none) = no bounding box but of at most one
    rectangle or disk meets the interval's wedge / none at all (``shape_gammas``, with a 1e-4
    rad margin). Where one is true, a light ray inside hits nothing else than that one shape."""
    S, margin = slices.count, 1e-4
    lo, hi = shape_gammas(scene, frame, slices)
    dr.eval(lo, hi)     # its own kernel: the scatters below hold the frame's sizes as literals
    single = _of_kind(scene, SINGLE_PLANE)
    m, i = _shape_slice(len(scene.shapes()), S)
    weight = dr.select(dr.gather(mi.Bool, single, m), 1, 1 << 16)   # one-plane shapes + 2^16 others
    dg = opaque(dgamma)
    c_lo = dr.maximum(dr.ceil(((lo - margin) / dg - 0.5) / length - 1.0), 0.0)
    c_hi = dr.minimum(dr.floor(((hi + margin) / dg - 0.5) / length), count - 1.0)
    meets = (c_lo <= c_hi) & (lo <= hi)
    row = i * (count + 1)
    diff = dr.zeros(mi.Int32, S * (count + 1))
    dr.scatter_add(diff, mi.Int32(weight), row + mi.UInt32(dr.select(meets, c_lo, 0.0)), meets)
    dr.scatter_add(diff, -mi.Int32(weight), row + mi.UInt32(dr.select(meets, c_hi, 0.0)) + 1,
                   meets)
    total = dr.prefix_sum(diff) + diff               # inclusive: the boxes over each interval
    c = dr.arange(mi.UInt32, S * count)
    occupied = dr.gather(mi.Int32, total, (c // count) * (count + 1) + c % count)
    dr.eval(occupied)
    return occupied <= 1, occupied == 0


def trace_adaptive(scene: mi.Scene, frame: Frame, slices: Slices, n_gamma: int,
                   gamma_range: float, step: int, gamma_limit: mi.Float | None = None):
    """(B, traced): ``occluder_angle`` of every rectified light ray (flattened ``[slice,
    gamma]``; +inf: no hit, or beyond ``gamma_limit``) with the rays ``j = 0, C, ...,
    n_gamma`` of each slice traced (``C = COARSE``; ``j = n_gamma`` lies one past the end);
    an interval of C that is free of other shapes (``free_intervals``) and whose two rays hit
    one rectangle or disk, or miss, or lie beyond the limit, is a chord; in the others every
    ``step``-th ray is traced, and the intervals of ``step`` split where no chord may stand
    (module docstring); the number of rays traced.

    The traced rays' hits are kept per ``[slice, j]``, ``j <= n_gamma``. On a chord of length
    ``h = L dgamma``, the ray at ``x = (j - j0) dgamma`` has ``1/r = w0(x) / r0 + w1(x) / r1``,
    ``w0 = cos x - sin x cot h``, ``w1 = sin x / sin h``, and ``B = atan2(sin g, D / r - cos g)``
    (the arguments of ``occluder_angle`` times 1/r > 0)."""
    n, S, dg = n_gamma, slices.count, gamma_range / n_gamma
    step, w = min(step, n), n + 1
    shapes = scene.shapes()
    flat, single = _of_kind(scene, PLANAR), _of_kind(scene, SINGLE_PLANE)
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
        dr.scatter(shape, dr.select(hit, pi.shape_index, NO_SHAPE), cell)
        dr.scatter(prim, dr.select(hit, pi.prim_index, 0), cell)
        known = hit & (pi.shape_index < len(shapes))     # an instance: no chord
        dr.scatter(planar, ~hit | dr.gather(mi.Bool, flat, pi.shape_index, known), cell)
        dr.scatter(B, _angle(frame, t, dr.gather(mi.Float, sin_g, j),
                             dr.gather(mi.Float, cos_g, j)), row * n + j, j < n)
        dr.eval(r, shape, prim, planar, B)
        return dr.count(active) if gamma_limit is not None else mi.UInt32(dr.width(cell))

    def fill(first, L, blank=False):
        """B of the rays ``[j0, j0 + L)`` on the chords that start at the cells ``first``
        (``j0`` a multiple of L; the traced j0 recomputed): a thread per chord and packet of
        4 (2 for L = 2) rays, ``x`` from sin/cos of the packet's first offset rotated by o
        dgamma; ``blank``: +inf (chords between two misses, or beyond the limit)."""
        size = min(L, 4)
        P = L // size
        q = dr.arange(mi.UInt32, dr.width(first) * P)
        c0, p = dr.gather(mi.UInt32, first, q // P), q % P
        packet = mi.Array4f if size == 4 else mi.Array2f
        at = ((c0 // w) * n + c0 % w) // size + p
        if blank:
            dr.scatter(B, packet(dr.inf), at)
            return dr.eval(B)
        inv0, inv1 = (dr.rcp(dr.gather(mi.Float, r, c)) for c in (c0, c0 + L))
        j0 = c0 % w
        sin0, cos0 = dr.gather(mi.Float, sin_g, j0), dr.gather(mi.Float, cos_g, j0)
        xp = np.arange(P) * size * dg               # the packets' first offsets
        sin_p, cos_p = dr.gather(mi.Array2f, mi.Float(np.stack([np.sin(xp), np.cos(xp)], 1)
                                                      .ravel().astype(np.float32)), p)
        cot_h, csc_h = opaque(1.0 / math.tan(L * dg)), opaque(1.0 / math.sin(L * dg))
        angles = []
        for o in range(size):
            sx, cx = sin_p, cos_p                                        # x = p size dg + o dg
            if o:
                so, co = opaque(math.sin(o * dg)), opaque(math.cos(o * dg))
                sx, cx = sin_p * co + cos_p * so, cos_p * co - sin_p * so
            inv = (cx - sx * cot_h) * inv0 + (sx * csc_h) * inv1
            angles.append(dr.select(inv > 0, dr.atan2(
                sin0 * cx + cos0 * sx, opaque(frame.D) * inv - (cos0 * cx - sin0 * sx)), dr.inf))
        dr.scatter(B, packet(*angles), at)
        dr.eval(B)

    C = max(step, min(COARSE, n))
    k = n // C
    c = dr.arange(mi.UInt32, S * (k + 1))
    traced = trace((c // (k + 1)) * w + (c % (k + 1)) * C, False)   # a gamma fan per slice
    start = dr.arange(mi.UInt32, S * k)
    start = (start // k) * w + (start % k) * C     # intervals [start, start + C]
    if C > step:
        one, none = free_intervals(scene, frame, slices, dg, C, k)
        s0, s1 = dr.gather(mi.UInt32, shape, start), dr.gather(mi.UInt32, shape, start + C)
        hit = s0 != NO_SHAPE
        plane = hit & (s0 == s1) & dr.gather(mi.Bool, single, s0, hit) & one
        long = plane | (~hit & (s1 == NO_SHAPE) & none)
        if gamma_limit is not None:                # beyond the limit: +inf, whatever is there
            row = start // w
            beyond = ~_before_limit(gamma_limit, row, (mi.Float(start % w) + 0.5) * opaque(dg),
                                    dg)
            long, plane = long | beyond, plane & ~beyond
        dr.eval(long, plane, s0, s1)   # evaluated: a lazy gather of an array that is scattered
        for on, blank in ((dr.compress(plane), False), (dr.compress(long & ~plane), True)):
            if dr.width(on):
                fill(dr.gather(mi.UInt32, start, on), C, blank)
        fine = dr.gather(mi.UInt32, start, dr.compress(~long))
        m = C // step                              # the step intervals of the others
        if not dr.width(fine):
            return B, int(traced[0])
        q = dr.arange(mi.UInt32, dr.width(fine) * (m - 1))
        inside = dr.gather(mi.UInt32, fine, q // (m - 1)) + (q % (m - 1) + 1) * step
        traced += trace(inside, False)
        q = dr.arange(mi.UInt32, dr.width(fine) * m)
        start = dr.gather(mi.UInt32, fine, q // m) + (q % m) * step
    close = lambda r0, r1, L: dr.abs(r0 - r1) <= CHORD_TOLERANCE * dr.minimum(r0, r1)  # noqa: E731
    traced += split_chords(start, step, (r, shape, prim, planar), close, fill,
                           lambda cells: trace(cells, False))
    return B, int(traced[0])          # one read: the counts stay on the device until here


def split_chords(start, L: int, hits, close, fill, trace) -> mi.UInt32:
    """The intervals ``[start, start + L]`` (cells of the traced rays' ``hits = (distance,
    shape, prim, planar)``) whose two rays hit the same planar primitive at distances that
    ``close(d0, d1, L)`` accepts, or at equal distances (two misses), are chords:
    ``fill(first cells, L)``; every other one has its middle ray traced (``trace(cells)``,
    scattered rays: incoherent; it returns the number traced, on the device) and is split in
    two, down to single samples (``trace_adaptive``, ``sun_pass.rectify_sun``). Returns the
    number traced."""
    r, shape, prim, planar = hits
    traced = mi.UInt32(0)
    while L > 1:
        r0, r1 = dr.gather(mi.Float, r, start), dr.gather(mi.Float, r, start + L)
        chord = (dr.gather(mi.Bool, planar, start)
                 & (dr.gather(mi.UInt32, shape, start) == dr.gather(mi.UInt32, shape, start + L))
                 & (dr.gather(mi.UInt32, prim, start) == dr.gather(mi.UInt32, prim, start + L))
                 & (close(r0, r1, L) | (r0 == r1)))
        dr.eval(chord, r0, r1)    # evaluated: lazy gathers of arrays that are scattered
        on, split = dr.compress(chord), dr.gather(mi.UInt32, start, dr.compress(~chord))
        if dr.width(on):
            fill(dr.gather(mi.UInt32, start, on), L)
        if not dr.width(split):
            break
        L //= 2
        traced += trace(split + L)
        half = dr.arange(mi.UInt32, 2 * dr.width(split))
        start = dr.gather(mi.UInt32, split, half // 2) + (half % 2) * L   # the two halves
    return traced


def _angle(frame: Frame, r, sin_g, cos_g):
    """``occluder_angle`` from sin and cos of gamma."""
    finite = dr.isfinite(r)
    rr = dr.select(finite, r, 0.0)
    B = dr.select(finite, dr.atan2(rr * sin_g, opaque(frame.D) - rr * cos_g), dr.inf)
    return dr.select(dr.isnan(r), dr.nan, B)


def occluder_angle(frame: Frame, r, gamma):
    """B = atan2(r sin(gamma), D - r cos(gamma)) for a first hit at distance r (inf: none; a
    NaN distance stays NaN, for ``minmax.corrupt_slices`` to report)."""
    return _angle(frame, r, dr.sin(gamma), dr.cos(gamma))


def rectify(frame: Frame, slices: Slices, n_gamma: int, gamma_range: float, light,
            source: mi.Scene | ShadowMap | None, gamma_limit: mi.Float | None = None,
            step: int = 1, gamma_open: float = math.inf) -> Rectified:
    """B (and the spot weight) for every slice and gamma sample, from ``source``.

    ``source`` is the scene (mode "trace"), a ShadowMap (mode "resample") or None (no occluder).
    ``gamma_limit`` (per slice, radians): samples whose cell starts beyond it are not traced
    (``B = +inf``); no view ray of the slice reaches them. ``step`` (trace mode): every
    ``step``-th light ray traced, chords between (``trace_adaptive``); 1: every one traced.
    ``gamma_open`` (``shapes_gamma``, an unweighted light): light rays beyond it miss every
    shape; the map is ``open_end`` (its walks take the rays' parts beyond it as lit) when its
    range reaches it.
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
    if light.weighted:
        weight = light.weight(d)
        B = dr.select(weight > 0, B, -dr.inf)
        dr.eval(B, weight)
    else:
        dr.eval(B)
    return Rectified(B, weight, slices.count, n_gamma, gamma_range / n_gamma, traced,
                     light.weight_edges, gamma_open <= gamma_range)
