"""Step 2: epipolar rectification of the shadow map into ``B[slice, gamma]`` (docs/design.md §1).

For the light ray (alpha_i, gamma_j), gamma_j = (j + 0.5) * dgamma, whose first hit lies at
distance r from L: ``B = atan2(r sin(gamma), D - r cos(gamma))``, the view angle under which the
camera sees that occluder (+inf: no hit). A medium point (alpha, beta, gamma) is lit iff
``beta < B``. Spot lights: ``weight[slice, gamma]`` is the falloff of the light ray; where it
is 0 the ray carries no light and ``B = -inf``.
Modes: ``"trace"`` traces the rectified light rays, ``"resample"`` looks the distance up in a
shadow map (nearest texel), as the report does. With no source (a scene without shapes)
nothing is hit: ``B = +inf``.

Trace mode with ``step`` > 1 on a point light: where ``chords_pay`` (a scene with a curved
shape and at most ``CHORD_MAX_SHAPES`` shapes) and at least ``CHORD_MIN_FREE`` of the
intervals below are free, ``trace_adaptive``: a first fan traces every
``COARSE``-th light ray of a slice (and one past the last). An interval between two of them is a
chord when both rays hit one rectangle or disk and the interval's wedge meets no other shape's
bounding box, or both miss and it meets none (``free_intervals``; exact: nothing else can be
hit in it); every ray of the other intervals is traced. Elsewhere, and with ``step`` = 1, every
light ray is traced in one coherent launch. Both give the exact map. ``split_chords``, the
bisection between ``step``-spaced traced rays, serves the sun (``sun_pass.rectify_sun``).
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


CHORD_MAX_SHAPES = 32    # chords_pay: the most shapes for which the chords pay
CHORD_MIN_FREE = 0.5     # trace_adaptive: the least share of free intervals that it takes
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
    chords: bool = False       # trace mode: the free intervals took chords (``trace_adaptive``)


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


def chords_pay(scene: mi.Scene) -> bool:
    """The rule that picks ``trace_adaptive`` over tracing every light ray of a point light
    (``rectify`` with ``step`` > 1): the scene holds a curved shape (one not in ``PLANAR``: a
    sphere, a cylinder, a curve, an instance) and at most ``CHORD_MAX_SHAPES`` shapes. A traced
    ray costs most on curved shapes, which Mitsuba intersects in its own code (coherent, at
    512^2: 9.5 ns per ray on facing_light, 3.4-3.5 ns on shafts_point's and spot_window's
    triangles; ``scripts/ray_cost.py``, docs/design.md §8), so only there do the chords save
    more than their own passes cost (about 1 ms: the fan, ``free_intervals``, the host
    waits); with many shapes few intervals are free of other boxes (colonnade, 110: 0.34)
    while ``free_intervals`` grows with shapes x slices."""
    shapes = scene.shapes()
    return 0 < len(shapes) <= CHORD_MAX_SHAPES and any(
        int(x.shape_type()) not in PLANAR for x in shapes)


def trace_adaptive(scene: mi.Scene, frame: Frame, slices: Slices, n_gamma: int,
                   gamma_range: float, gamma_limit: mi.Float | None = None,
                   min_free: float = CHORD_MIN_FREE):
    """(B, traced): ``occluder_angle`` of every rectified light ray (flattened ``[slice,
    gamma]``; +inf: no hit, or beyond ``gamma_limit``), the same as tracing every one (to
    float32 on the chords), and the number of light rays traced; None (nothing traced) where
    fewer than ``min_free`` of the intervals below are free of boxes but one rectangle's or
    disk's (``free_intervals``) or lie beyond the limit: few could be chords.

    A first fan traces the rays ``j = 0, C, ..., n_gamma`` of each slice (``C = min(COARSE,
    n_gamma)``; ``j = n_gamma`` lies one past the end), its lanes ordered ``[j, slice]`` so
    that neighbours are neighbouring rays. The interval ``[j0, j0 + C]`` is a chord where
    ``free_intervals`` finds its wedge free of every other shape's bounding box and both rays
    hit one rectangle or disk (``1/r = w0 / r0 + w1 / r1`` at ``x = (j - j0) dgamma``,
    ``w0 = cos x - sin x cot h``, ``w1 = sin x / sin h``, ``h = C dgamma``: a line in polar
    coordinates about L), or both miss and it meets no box (+inf), or it starts beyond the
    limit (+inf). Every ray of the other intervals is traced, in one coherent launch of whole
    intervals; each chord and each traced ray is written once into the map."""
    n, S, dg = n_gamma, slices.count, gamma_range / n_gamma
    C = min(COARSE, n)
    k, h = n // C, C * dg
    shapes, single = scene.shapes(), _of_kind(scene, SINGLE_PLANE)
    origin, S_ = vec3(frame.L, mi.Point3f), opaque(S, mi.UInt32)
    one, none = free_intervals(scene, frame, slices, dg, C, k)
    row, c = divide(dr.arange(mi.UInt32, S * k), k, S * k)        # interval row k + c
    beyond = mi.Bool(False) if gamma_limit is None else ~_before_limit(   # +inf, whatever is there
        gamma_limit, row, (mi.Float(c * C) + 0.5) * opaque(dg), dg)
    if dr.count(one | beyond)[0] < min_free * S * k:
        return None
    col, frow = divide(dr.arange(mi.UInt32, (k + 1) * S), S, (k + 1) * S)  # fan lane col S + row
    d, gamma = _ray(frame, slices, dg, frow, col * C)
    active = _before_limit(gamma_limit, frow, gamma, dg)
    pi = scene.ray_intersect_preliminary(mi.Ray3f(origin, d), coherent=True, active=active)
    hit = pi.is_valid()
    r_fan = dr.select(hit, pi.t, dr.inf)
    on_plane = hit & dr.gather(mi.Bool, single, pi.shape_index,
                               hit & (pi.shape_index < len(shapes)))   # an instance: no chord
    code = dr.select(on_plane, pi.shape_index, dr.select(hit, mi.UInt32(NO_SHAPE - 1),
                                                         mi.UInt32(NO_SHAPE)))
    traced = dr.count(active) if gamma_limit is not None else mi.UInt32((k + 1) * S)
    dr.eval(r_fan, code, traced)
    s0 = dr.gather(mi.UInt32, code, c * S_ + row)
    s1 = dr.gather(mi.UInt32, code, (c + 1) * S_ + row)
    plane = (s0 == s1) & (s0 < NO_SHAPE - 1) & one & ~beyond
    blank = ((s0 == NO_SHAPE) & (s1 == NO_SHAPE) & none) | beyond
    fine = ~plane & ~blank
    dr.eval(plane, fine)
    B = dr.full(mi.Float, dr.inf, S * n)

    def rays(intervals):
        """(row, j, offset in the interval) of every ray of ``intervals``, interval-major."""
        q = dr.arange(mi.UInt32, dr.width(intervals) * C)
        iv, o = dr.gather(mi.UInt32, intervals, q // C), q % C
        return iv // k, (iv % k) * C + o, o

    listed = dr.compress(plane)
    if dr.width(listed):
        row, j, o = rays(listed)
        r0, r1 = (dr.gather(mi.Float, r_fan, (j // C + e) * S_ + row) for e in (0, 1))
        sx, cx = dr.sincos(mi.Float(o) * opaque(dg))
        inv = (cx - sx * opaque(1.0 / math.tan(h))) / r0 + sx * opaque(1.0 / math.sin(h)) / r1
        dr.scatter(B, occluder_angle(frame, dr.select(inv > 0, dr.rcp(inv), dr.inf),
                                     (mi.Float(j) + 0.5) * opaque(dg)), row * n + j)
        dr.eval(B)
    listed = dr.compress(fine)
    if dr.width(listed):
        row, j, _ = rays(listed)
        d, gamma = _ray(frame, slices, dg, row, j)
        active = _before_limit(gamma_limit, row, gamma, dg)
        pi = scene.ray_intersect_preliminary(mi.Ray3f(origin, d), coherent=True, active=active)
        dr.scatter(B, occluder_angle(frame, dr.select(pi.is_valid(), pi.t, dr.inf), gamma),
                   row * n + j)
        traced += dr.count(active) if gamma_limit is not None else mi.UInt32(dr.width(j))
        dr.eval(B, traced)
    return B, int(traced[0])


def split_chords(start, L: int, hits, close, fill, trace) -> mi.UInt32:
    """The intervals ``[start, start + L]`` (cells of the traced rays' ``hits = (distance,
    shape, prim, planar)``) whose two rays hit the same planar primitive at distances that
    ``close(d0, d1, L)`` accepts, or at equal distances (two misses), are chords:
    ``fill(first cells, L)``; every other one has its middle ray traced (``trace(cells)``,
    scattered rays: incoherent; it returns the number traced, on the device) and is split in
    two, down to single samples (``sun_pass.rectify_sun``). Returns the number traced."""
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
    (``B = +inf``); no view ray of the slice reaches them. ``step`` (trace mode) > 1: the
    chords of ``trace_adaptive`` where ``chords_pay`` and it finds enough free intervals;
    1: every light ray traced.
    ``gamma_open`` (``shapes_gamma``, an unweighted light): light rays beyond it miss every
    shape; the map is ``open_end`` (its walks take the rays' parts beyond it as lit) when its
    range reaches it.
    """
    d, gamma = light_rays(frame, slices, n_gamma, gamma_range)
    traced, adaptive = 0, None
    if source is None:
        B = dr.full(mi.Float, dr.inf, dr.width(gamma))
    elif isinstance(source, ShadowMap):
        B = occluder_angle(frame, source.lookup(d), gamma)
    elif step > 1 and chords_pay(source) and (adaptive := trace_adaptive(
            source, frame, slices, n_gamma, gamma_range, gamma_limit)) is not None:
        B, traced = adaptive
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
                     light.weight_edges, gamma_open <= gamma_range, adaptive is not None)
