"""The sun's in-scatter (a ``directional`` light in a bounded fog): the epipolar pass of a
light at infinity, and its closed-form integral (docs/design.md §3b).

Axis ``a``: the unit vector towards the sun. The slices are the planes through the camera C
that hold ``a`` (the epipole is the sun's vanishing point), so ``beta = angle(w, a)`` and
``alpha`` are those of ``epipolar.view_angles``. In the plane of a view ray, a point at
distance t lies on the sun ray at offset ``s = t sin(beta)`` from the axis line through C, at
axial position ``p = t cos(beta)``. The sun ray ``(alpha, s)`` is the line
``C + s e(alpha) + p a``; if the first occluder met from the sun lies at ``p_occ(s)``, the
point is lit iff ``p > p_occ(s)``, that is iff ``beta < B(s) = atan2(s, p_occ(s))`` (+inf: no
occluder). So the rectified map is ``B[slice, s_j]``, ``s_j = (j + 1/2) ds``, and the min-max
trees and their walk are those of the point lights with ``s`` in the place of gamma; a view
ray spans ``s in [t0 sin(beta), t1 sin(beta)]`` over its fog segment ``[t0, t1]``.

Along a view ray the phase ``rho(cos beta)`` is constant, and

    L_in = sigma_s E rho(cos beta) exp(-sigma_t t0) Int_lit exp(-sigma_t ((t - t0) + l(t))) dt

with ``l(t)`` the length of the sun ray inside the (convex) fog volume from ``x(t)``. In a box
(a cube, or a mesh whose sun rays leave through at most EXACT_FACES faces) ``l`` is the least
of the faces' lines in t, so linear between the points where two cross: those are the
nodes, and the integral is exact. Otherwise (a sphere) ``l`` is evaluated exactly at
``K + 1`` points evenly spaced over ``[t0, t1]`` and taken linear between them
(``sun_path``: K doubles from NODES while Richardson's estimate of that error exceeds
PATH_TOL). Linear ``l`` makes the integral closed-form: on a part from ``t_k``, with slope
``m_k`` of l, ``Int_0^x exp(-sigma_t (t_k - t0 + l_k)) exp(-c x) dx``, ``c = sigma_t (1 + m_k)``,
``Int_0^x exp(-c y) dy = (1 - exp(-c x)) / c`` (``x`` as ``c -> 0``). A lit run adds
``H(t_b) - H(t_a)`` of the antiderivative ``H``; no low-rank table is needed. ``exp(-sigma_t
t0)`` is the camera attenuation from the camera, as for the other lights (``render``'s near
clip factor takes it from the fog entry).
"""
from __future__ import annotations

import functools
import math

import drjit as dr
import mitsuba as mi
import numpy as np

from . import envelope
from .epipolar import Frame, hidden_rays, sin_beta, view_angles
from .light_pass import LightPass, _slice_gamma_limit, check_stage_data, frame_slices
from .lowrank import phase_hg
from .minmax import build_tree
from .rectify import NO_SHAPE, PLANAR, Rectified, _of_kind, split_chords
from .radiance import (RECORD_RUNS, SHORT_LEAVES, SHORT_STEPS, WALKERS, _picks, _zeros,
                       correct_edges, mixed_sums, spread)
from .scene import corners, opaque, vec3
from .shadow_map import SunMap, render_sun_map
from .volume import exit_length

NODES = 16        # parts of a view ray's fog segment over which l(t) is linear (at first)
MAX_NODES = 256   # ... doubled up to this many while a part's midpoint is off by > PATH_TOL
PATH_TOL = 0.01   # SunPath.error x a ray's in-scatter allowed, in the image's 99th percentiles
SERIES = 1e-3     # |c x| below which (1 - exp(-c x)) / c takes its series


def sun_frame(camera_origin, axis) -> Frame:
    """Epipolar frame of the sun: axis ``a`` towards it, ``D = inf`` (no light position)."""
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    e1, e2 = mi.scalar_rgb.coordinate_system(mi.ScalarVector3f(a))
    return Frame(np.asarray(camera_origin, np.float64), None, math.inf, a,
                 np.array(e1, np.float64), np.array(e2, np.float64))


def top(scene: mi.Scene, frame: Frame) -> float:
    """Axial position (along ``a`` from C) beyond every shape: where sun rays are started."""
    return float(np.max((corners(scene.bbox()) - frame.C) @ frame.a)) + 1.0 \
        if scene.shapes() else 0.0


def sun_rays(frame: Frame, slices, row, j, ds: float, p_top: float):
    """(origins, offsets s) of the sun rays ``(slice row, j)``: the points
    ``C + s_j e(alpha_row) + p_top a``, ``s_j = (j + 1/2) ds``; each is traced along ``-a``."""
    alpha = slices.alpha(row)
    s = (mi.Float(j) + 0.5) * opaque(ds)
    e = dr.cos(alpha) * vec3(frame.e1) + dr.sin(alpha) * vec3(frame.e2)
    return vec3(frame.C + p_top * frame.a, mi.Point3f) + s * e, s


CHORD_SLOPE = 8.0   # rectify_sun: a chord where |t1 - t0| <= this x its length in s (the
                    # plane is not grazed by the sun rays, whose hits then move fast with s)


CHORD_SAMPLES = 1024    # chord_step: the sun-ray count at which rectify_step is the stride


def chord_step(rectify_step: int, n: int) -> int:
    """The stride of ``rectify_sun``'s traced sun rays for ``n`` samples a slice:
    ``rectify_step`` at CHORD_SAMPLES, proportionally less with fewer samples (at least 1),
    so that the traced rays lie at most ``rectify_step`` / CHORD_SAMPLES of the range apart
    whatever ``gamma_samples``: two misses that far apart can hide a thin occluder (sun_behind
    at 64 samples: in-scatter relMSE 3.5e-3 with a stride of 4, 8.0e-4 tracing every ray)."""
    return max(1, min(rectify_step, rectify_step * n // CHORD_SAMPLES, n))


def rectify_sun(source, frame: Frame, slices, n: int, ds: float,
                s_limit: mi.Float | None = None, step: int = 1) -> Rectified:
    """``B[slice, j] = atan2(s_j, p_occ)`` (+inf where the sun ray meets nothing), the sun
    rays traced from beyond the scene along ``-a`` (``source`` the scene) or looked up in an
    orthographic ``SunMap``; in the scene, those whose cell starts beyond their slice's
    ``s_limit`` are not traced (no view ray of the slice reaches them).

    ``step`` > 1 (a power of two; ``chord_step`` of ``Settings.rectify_step``): the rays
    ``j = 0, step, ...`` of each slice are traced (up to one at or past the last). An interval
    between two traced rays that hit the same planar primitive (``rectify.PLANAR``: a
    triangle, a rectangle, a disk) with ``|t1 - t0| <= CHORD_SLOPE (j1 - j0) ds``, or that
    both miss, gives the rays inside it the chord: in the slice plane the sun rays are
    parallel lines at offsets s, so the distance t along ``-a`` to a plane is linear in s
    (exact), and two misses leave them at +inf; any other interval has its middle ray traced
    and is split in two, down to single samples (``rectify.split_chords``). An occluder that
    lies wholly between two traced rays which both hit one primitive behind it, or both miss
    (narrower than ``step`` samples), is missed; ``step`` = 1 traces them all."""
    S = slices.count
    if isinstance(source, SunMap):
        idx = dr.arange(mi.UInt32, S * n)
        o, s = sun_rays(frame, slices, idx // n, idx % n, ds, 0.0)
        p_occ = source.occluder(o) - opaque(float(frame.C @ frame.a))
        B = dr.select(dr.isfinite(p_occ), dr.atan2(s, p_occ), dr.inf)
        dr.eval(B)
        return Rectified(B, None, S, n, ds, 0)
    p_top = top(source, frame)
    step = min(step, n)
    k = -(-n // step)                     # intervals of a slice; cells j = 0 .. k step
    w = k * step + 1
    flat = _of_kind(source, PLANAR)
    shapes = len(source.shapes())
    B = dr.empty(mi.Float, S * n)
    t_hit, planar = dr.empty(mi.Float, S * w), dr.empty(mi.Bool, S * w)
    shape, prim = dr.empty(mi.UInt32, S * w), dr.empty(mi.UInt32, S * w)

    def trace(cell, coherent):
        """Trace the sun rays of ``cell`` (positions in ``[slice, j]``, j < w) into the
        arrays; the number traced (on the device)."""
        row, j = cell // w, cell % w
        o, s = sun_rays(frame, slices, row, j, ds, p_top)
        active = mi.Bool(True) if s_limit is None else \
            s - opaque(0.5 * ds) < dr.gather(mi.Float, s_limit, row)
        pi = source.ray_intersect_preliminary(mi.Ray3f(o, vec3(-frame.a)),
                                              coherent=coherent, active=active)
        hit = pi.is_valid() & active
        t = dr.select(hit, pi.t, dr.inf)
        known = hit & (pi.shape_index < shapes)          # an instance: no chord
        dr.scatter(t_hit, t, cell)
        dr.scatter(shape, dr.select(hit, pi.shape_index, NO_SHAPE), cell)
        dr.scatter(prim, dr.select(hit, pi.prim_index, 0), cell)
        dr.scatter(planar, ~hit | dr.gather(mi.Bool, flat, pi.shape_index, known), cell)
        dr.scatter(B, dr.select(hit, dr.atan2(s, opaque(p_top) - t), dr.inf), row * n + j,
                   j < n)
        dr.eval(t_hit, shape, prim, planar, B)
        return dr.count(active) if s_limit is not None else mi.UInt32(dr.width(cell))

    def fill(first, L):
        """B of the L - 1 rays inside the chords that start at the cells ``first``: the
        distance ``t`` linear in s between the two traced rays' (+inf: two misses)."""
        q = dr.arange(mi.UInt32, dr.width(first) * (L - 1))
        c0 = dr.gather(mi.UInt32, first, q // (L - 1))
        x = mi.Float(q % (L - 1) + 1) * (1.0 / L)
        a, b = (dr.gather(mi.Float, t_hit, c0 + d) for d in (0, L))
        row, j = c0 // w, c0 % w + q % (L - 1) + 1
        s = (mi.Float(j) + 0.5) * opaque(ds)
        t = a + (b - a) * x
        dr.scatter(B, dr.select(dr.isfinite(a), dr.atan2(s, opaque(p_top) - t), dr.inf),
                   row * n + j, j < n)
        dr.eval(B)

    c = dr.arange(mi.UInt32, S * (k + 1))
    traced = trace((c // (k + 1)) * w + (c % (k + 1)) * step, True)
    start = dr.arange(mi.UInt32, S * k)
    start = (start // k) * w + (start % k) * step        # intervals [start, start + step]
    traced += split_chords(start, step, (t_hit, shape, prim, planar),
                           lambda t0, t1, L: dr.abs(t1 - t0) <= opaque(CHORD_SLOPE * L * ds),
                           fill, lambda cells: trace(cells, False))
    return Rectified(B, None, S, n, ds, int(traced[0]))


def _decay(c, x):
    """(``Int_0^x exp(-c y) dy``, ``exp(-c x)``): ``(1 - exp(-c x)) / c``, its series where
    ``|c x|`` is small."""
    cx = c * x
    decay = dr.exp(-cx)
    series = x * (1.0 - 0.5 * cx + cx * cx * (1.0 / 6.0))
    exact = (1.0 - decay) / dr.select(cx == 0, 1.0, c)
    return dr.select(dr.abs(cx) < SERIES, series, exact), decay


def _inverse(x):
    """``1 / x`` where ``x > 0``, else 0 (an empty part)."""
    return dr.select(x > 0, 1.0 / dr.select(x > 0, x, 1.0), 0.0)


EXACT_FACES = 3   # a planar volume whose sun rays leave through at most this many faces (a
                  # box): l is exact between the kinks of its exit faces (``exit_faces``)


def exit_faces(volume, axis) -> list | None:
    """``[(n, c, n.a)]`` of the face planes of a cube or mesh volume (inside: ``n.x <= c``) that
    the sun rays leave through (``n.a > 0``): ``l(x) = min (c - n.x) / (n.a)`` over them
    (``volume.exit_length``); None for a sphere or more than EXACT_FACES of them."""
    if volume.kind == "sphere":
        return None
    faces = [(np.asarray(p[:3], np.float64), float(p[3]), float(np.dot(p[:3], axis)))
             for p in volume.planes]
    faces = [f for f in faces if f[2] > 0]
    return faces if len(faces) <= EXACT_FACES else None


def _kinks(faces, origin, w, t0, t1) -> tuple:
    """Along the view rays ``origin + t w``, ``l`` of ``exit_faces`` is the least of the lines
    ``l_f(t) = A_f + B_f t``, ``A_f = (c - n.origin) / (n.a)``, ``B_f = -(n.w) / (n.a)``: linear
    between the points where two of them cross. Returns (lines, nodes): the nodes ``t0 <=
    ... <= t1`` (the crossings clipped to the segment, sorted)."""
    lines = [(opaque((c - float(n @ origin)) / cos), dr.dot(vec3(n), w) * (-1.0 / cos))
             for n, c, cos in faces]
    cross = []
    for i in range(len(lines)):
        for j in range(i + 1, len(lines)):
            (a0, b0), (a1, b1) = lines[i], lines[j]
            db = b0 - b1
            t = (a1 - a0) / dr.select(db == 0, 1.0, db)
            cross.append(dr.clip(dr.select(db == 0, t1, t), t0, t1))
    for i in range(len(cross)):                 # a sorting network (at most 3 values)
        for j in range(len(cross) - 1 - i):
            lo, hi = dr.minimum(cross[j], cross[j + 1]), dr.maximum(cross[j], cross[j + 1])
            cross[j], cross[j + 1] = lo, hi
    return lines, [t0, *cross, t1]


class SunPath:
    """Per view ray ``origin + t w`` over its fog segment ``[t0, t1]``: ``l`` and the
    antiderivative ``H`` (per channel, from t0) at the ``K + 1`` nodes, as packets
    ``(l, H_r, H_g, H_b)`` at ``ray (K + 1) + k``; ``at`` gives ``H(t)`` anywhere in the
    segment (module docstring). The nodes: the kinks of l (``exact``: a volume of
    ``exit_faces``; l linear between them, ``error`` 0), else ``nodes`` parts of equal length.
    ``error``: per ray, ``sum_pairs |I_2h - I_h| / 3`` over ``H(t1)`` (the channel of the
    largest sigma_t), ``I_2h`` the integral over two neighbouring parts with l linear across
    both, ``I_h`` theirs (Richardson's estimate of the error of linear l at spacing h): the
    relative error that linear l may cause."""

    def __init__(self, volume, sigma_t, axis, origin, w, t0, t1, nodes: int = NODES):
        faces = exit_faces(volume, axis)
        self.exact = faces is not None
        self.t0 = t0
        self.sig = [opaque(float(v)) for v in sigma_t]
        #: the channel whose integrals each channel reads (a grey fog: channel 0's)
        self.alike = [int(np.flatnonzero(np.asarray(sigma_t) == v)[0]) for v in sigma_t]
        c_max = self.alike[int(np.argmax(sigma_t))]
        chans = sorted(set(self.alike))
        N = dr.width(t0)
        if self.exact:
            lines, taus = _kinks(faces, origin, w, t0, t1)
            self.ends = dr.ravel(mi.Array4f(*(taus[1:] + [t1] * (5 - len(taus)))))

            def exit_at(k):
                return dr.maximum(functools.reduce(dr.minimum, [a + b * taus[k]
                                                                for a, b in lines]), 0.0)
        else:
            self.h = h = (t1 - t0) * (1.0 / nodes)

            def exit_at(x):                 # at t0 + x h
                return exit_length(volume, vec3(origin, mi.Point3f) + (t0 + x * h) * w, axis)
        self.K = K = len(taus) - 1 if self.exact else nodes
        l0 = exit_at(0)
        E = [dr.exp(-self.sig[c] * l0) for c in chans]   # exp(-sig (t - t0 + l)) at the node
        H = [dr.zeros(mi.Float, N) for _ in chans]

        def part(l_a, l_b, hk, inv_h, E, H):
            """Node k from node k-1 over a part of length ``hk`` (``inv_h``: ``_inverse(hk)``):
            (E, H, the channels' integrals over the part)."""
            m = (l_b - l_a) * inv_h
            parts, E_out = [], []
            for c, e in zip(chans, E):        # one exp a part
                e1, decay = _decay(self.sig[c] * (1.0 + m), hk)
                parts.append(e * e1)
                E_out.append(e * decay)
            return E_out, [v + q for v, q in zip(H, parts)], parts

        def packet(l, H):
            return [l, *(H[chans.index(c)] for c in self.alike)]
        top = chans.index(c_max)
        if self.exact:                          # the kinks: at most 4 parts, unrolled
            nodes_, err, l_prev = packet(l0, H), 0.0, l0
            for k in range(1, K + 1):
                l_k = exit_at(k)
                hk = taus[k] - taus[k - 1]
                E, H, _ = part(l_prev, l_k, hk, _inverse(hk), E, H)
                nodes_ += packet(l_k, H)
                l_prev = l_k
            self.packets = dr.ravel(mi.ArrayXf(*nodes_))   # one launch: every node of every ray
        else:                                   # one Dr.Jit loop over the parts
            self.packets = dr.empty(mi.Float, N * (K + 1) * 4)
            ray = dr.arange(mi.UInt32, N)
            dr.scatter(self.packets, mi.Array4f(*packet(l0, H)), ray * (K + 1))
            inv_h = _inverse(h)

            def body(k, l_prev, l_prev2, E, H, err, E_pair, part_prev):
                l_k = exit_at(mi.Float(k))
                E, H, parts = part(l_prev, l_k, h, inv_h, E, H)
                even = k % 2 == 0               # Richardson on pairs: one part of 2h against two
                e1, _ = _decay(self.sig[c_max] * (1.0 + (l_k - l_prev2) * 0.5 * inv_h), 2 * h)
                err = dr.select(even, err + dr.abs(E_pair * e1 - part_prev - parts[top])
                                * (1.0 / 3.0), err)
                E_pair = dr.select(even, E[top], E_pair)
                dr.scatter(self.packets, mi.Array4f(*packet(l_k, H)), ray * (K + 1) + k)
                return k + 1, l_k, l_prev, E, H, err, E_pair, parts[top]
            zero = dr.zeros(mi.Float, N)
            _, _, _, E, H, err, _, _ = dr.while_loop(
                (mi.UInt32(1), l0, mi.Float(l0), E, H, mi.Float(zero), mi.Float(E[top]),
                 mi.Float(zero)), lambda k, *_: k <= K, body, label="sun_path")
        self.error = err / dr.maximum(H[top], 1e-30)
        dr.eval(self.packets, self.error, *([self.ends] if self.exact else []))

    def _part(self, c: int, start, l_a, l_b, x, h):
        """``Int exp(-sigma_t ((t - t0) + l(t))) dt`` of channel ``c`` over the first ``x`` of
        the part ``[t0 + start, t0 + start + h]``, l linear from ``l_a`` to ``l_b`` on it."""
        sig = self.sig[c]
        m = dr.select(h > 0, (l_b - l_a) / dr.select(h > 0, h, 1.0), 0.0)
        return dr.exp(-sig * (start + l_a)) * _decay(sig * (1.0 + m), x)[0]

    def _locate(self, t, t0, ray, active):
        """(part k, its start from t0, its length) of the points ``t`` of the rays ``ray``."""
        K = self.K
        if not self.exact:
            h = self.h if ray is None else dr.gather(mi.Float, self.h, ray, active)
            k = mi.UInt32(dr.clip(dr.floor((t - t0) / dr.select(h > 0, h, 1.0)), 0.0, K - 1.0))
            return k, mi.Float(k) * h, h
        ends = dr.gather(mi.Array4f, self.ends, ray, active)    # nodes 1 .. K (t1 padded)
        k, start, end = mi.UInt32(0), t0, ends[0]
        for j in range(1, K):                   # past node j: part j
            past = t >= ends[j - 1]
            k = dr.select(past, j, k)
            start, end = dr.select(past, ends[j - 1], start), dr.select(past, ends[j], end)
        return k, start - t0, end - start

    def at(self, t, ray=None, active=True) -> list:
        """``[H_r, H_g, H_b](t)`` of the rays ``ray`` (default: all, in order)."""
        K = self.K
        t0 = self.t0 if ray is None else dr.gather(mi.Float, self.t0, ray, active)
        ray = dr.arange(mi.UInt32, dr.width(self.t0)) if ray is None else ray
        k, start, h = self._locate(t, t0, ray, active)
        here = dr.gather(mi.Array4f, self.packets, ray * (K + 1) + k, active)
        l_next = dr.gather(mi.Array4f, self.packets, ray * (K + 1) + k + 1, active)[0]
        x = dr.maximum(t - t0 - start, 0.0)
        part = {c: self._part(c, start, here[0], l_next, x, h) for c in set(self.alike)}
        return [here[1 + c] + part[c] for c in self.alike]


def sun_path(volume, sigma_t, axis, origin, w, t0, t1, rho, warnings: dict,
             width: int | None = None) -> SunPath:
    """The ``SunPath`` of the rays with NODES nodes, doubled up to MAX_NODES while some ray's
    ``error`` (0 where ``exact``), times its unshadowed in-scatter ``u = rho exp(-sigma_t t0)
    H(t1)`` over the 99th percentile of u (the error metric's scale; over ``width`` rays, the
    ones not given with u = 0: the image's), exceeds PATH_TOL (a sun ray grazes a face, the
    fog is dense); rays still over it are named in ``warnings["sun path"]``."""
    K, c = NODES, int(np.argmax(sigma_t))
    width = dr.width(t0) if width is None else width
    while True:
        path = SunPath(volume, sigma_t, axis, origin, w, t0, t1, K)
        if path.exact:                  # l exact: nothing to refine
            return path
        u = np.asarray(rho * dr.exp(-float(sigma_t[c]) * t0) * path.at(t1)[c])
        scale = float(np.percentile(np.pad(u, (0, width - u.size)), 99)) or 1.0
        bad = path.error * u > PATH_TOL * scale
        over = dr.count(bad)[0]
        if not over or K >= MAX_NODES:
            break
        K *= 2
    if over:
        warnings["sun path"] = (
            f"{over} of {width} rays: the sun's optical depth in the fog, linear "
            f"between {K} nodes along each ray, may put their in-scatter off by up to "
            f"{float(dr.max(dr.select(bad, path.error * u, 0.0))[0]) / scale:.3g} of the "
            f"image's 99th percentile (> {PATH_TOL:g}; a sun ray grazing the volume's face, "
            "a dense fog)")
    return path


def _accumulator(path: SunPath, ray, inv):
    """``accumulate(acc, s, coeff, active)``: ``acc_c += coeff H_c(s inv)`` of the view rays
    ``ray`` of ``path`` (None: the lanes'), ``inv = 1 / sin(beta)``."""
    def accumulate(acc, s, coeff, active):
        H = path.at(s * inv, ray, active)
        return tuple(dr.select(active, dr.fma(coeff, h, a), a) for a, h in zip(acc, H))
    return accumulate


def _visible(scene, frame: Frame, w, inv):
    """``visible(s, active) -> (lit, 1)``: whether the view rays ``w``'s point at ``t = s
    inv`` sees the sun (a shadow ray along ``a``)."""
    def visible(s, active):
        x = vec3(frame.C, mi.Point3f) + (s * inv) * w
        return ~scene.ray_test(mi.Ray3f(x, dr.zeros(mi.Vector3f, dr.width(x)) + vec3(frame.a)),
                               active), 1.0
    return visible


def integrate_sun(frame: Frame, slices, rect, tree, scene, path: SunPath, direction, beta,
                  alpha, t0, t1, settings, checked: bool = False):
    """Per view ray, ``[sum_c]`` of ``Int_lit exp(-sigma_t ((t - t0) + l(t))) dt`` over
    ``[t0, t1]``: the walk (``radiance.WALKERS[settings.traversal]``) over ``s = t
    sin(beta)``, each lit run adding ``H(t_b) - H(t_a)``; where the two blended slices
    disagree, the ray's own visibility towards the sun decides (``radiance.correct_edges``,
    with ``Settings.resolve_edges``); rays whose segment spans
    fewer than ``SHORT_LEAVES`` leaves trace it at ``SHORT_STEPS`` midpoints instead. Without
    a tree (nothing occludes) ``H(t1)``. Returns (sums, walk or None, short rays, the sums
    over the leaves where the blended slices disagree or None: ``radiance.mixed_sums`` where
    they are not resolved and the rays are ``checked``)."""
    N = dr.width(beta)
    sb = sin_beta(beta)
    if tree is None:
        return path.at(t1), None, 0, None
    inv = 1.0 / dr.maximum(sb, 1e-30)
    interpolate = settings.slice_interpolation == "linear"
    resolve = interpolate and settings.resolve_edges
    blended = checked and interpolate and not resolve
    walk = WALKERS[settings.traversal](tree, rect, _picks(slices, alpha, interpolate), beta,
                                       t0 * sb, t1 * sb, _zeros(3, N),
                                       _accumulator(path, None, inv),
                                       RECORD_RUNS if resolve or blended else 0)
    acc = walk.acc
    mixed = mixed_sums(walk, rect, None, t0 * sb, t1 * sb, _accumulator(path, None, inv),
                       3) if blended else None
    short = (t1 > t0) & ((t1 - t0) * sb < opaque(SHORT_LEAVES * rect.dgamma))
    idx = dr.compress((walk.mixed > 0) & ~short)      # ``_short`` replaces the short rays' sums
    if resolve and dr.width(idx):
        b, a, w, c0, c1, inv_ = (dr.gather(type(v), v, idx)
                                 for v in (beta, alpha, direction, t0, t1, inv))
        runs = [[dr.gather(mi.UInt32, v, idx) for v in vs]
                for vs in (walk.run_start, walk.run_length)]
        delta = correct_edges(rect, _picks(slices, a, True), *runs, b, c0 * sin_beta(b),
                              c1 * sin_beta(b), _visible(scene, frame, w, inv_),
                              _accumulator(path, idx, inv_), 3)
        acc = tuple(v + d for v, d in zip(acc, spread(delta, idx, N)))
    idx = dr.compress(short)
    if dr.width(idx):
        exact = _short(scene, frame, path, idx, *(dr.gather(type(v), v, idx)
                                                  for v in (direction, t0, t1)))
        acc = tuple(dr.select(short, e, v) for v, e in zip(acc, spread(exact, idx, N)))
    dr.eval(acc)
    return list(acc), walk, dr.width(idx), mixed


def _short(scene, frame: Frame, path: SunPath, ray, w, t0, t1):
    """``sum_j V_j (H(t_j+1) - H(t_j))`` over ``SHORT_STEPS`` equal parts of ``[t0, t1]`` of
    the view rays ``ray`` (directions ``w``), ``V_j`` traced towards the sun from the part's
    centre; in one launch of ``SHORT_STEPS + 1`` lanes a ray, lane ``k`` the node ``t_k`` and
    the part after it: the sum is ``sum_k (V_(k-1) - V_k) H(t_k)`` (``V_-1 = V_K = 0``)."""
    K = SHORT_STEPS
    lane = dr.arange(mi.UInt32, dr.width(ray) * (K + 1))
    r, k = lane // (K + 1), lane % (K + 1)
    w_, t0_, t1_ = (dr.gather(type(v), v, r) for v in (w, t0, t1))
    step = (t1_ - t0_) * (1.0 / K)
    part = k < K
    x = vec3(frame.C, mi.Point3f) + (t0_ + (mi.Float(k) + 0.5) * step) * w_
    lit = mi.Float(part & ~scene.ray_test(mi.Ray3f(x, dr.zeros(mi.Vector3f, dr.width(x))
                                                     + vec3(frame.a)), part))
    dr.eval(lit)
    before = dr.gather(mi.Float, lit, lane - 1, k > 0)            # 0 at k = 0
    H = path.at(t0_ + mi.Float(k) * step, dr.gather(mi.UInt32, ray, r))
    terms = [(before - lit) * h for h in H]
    dr.eval(terms)      # one kernel (each sum would evaluate its channel's H apart)
    return [dr.block_sum(v, K + 1) for v in terms]


def sun_pass(setup, light, rays, fog, settings, cache, clock) -> LightPass:
    """The in-scatter of the sun ``light`` over the camera rays ``rays`` on their fog segments
    ``fog = (t0, t1)`` (the module docstring); ``render`` checks that a fog volume bounds the
    medium."""
    cam, med = setup.camera, setup.medium
    N = dr.width(rays.depth)
    out = LightPass(dr.zeros(mi.Color3f, N))
    if settings.skips and not np.any(light.intensity > 0):
        out.skipped["light"] = "reaches no visible point: zero intensity"
        return out
    frame = sun_frame(cam.origin, light.axis)
    slices = frame_slices(setup, frame, cam, settings, cache, light, light.key())
    beta, alpha = view_angles(frame, rays.direction)
    t0, t1 = fog
    s1 = t1 * sin_beta(beta)
    span = float(dr.max(dr.select(t1 > t0, s1, 0.0))[0])
    n = settings.gamma_samples
    ds = max(span, 1e-6) * (1 + 1e-4) / n
    clock.lap("epipolar", beta, alpha)
    rect = tree = None
    if len(setup.scene.shapes()) or not settings.skips:
        source, limit = setup.scene, None
        if settings.rectification == "resample":
            res = settings.shadow_map_size
            build = lambda: render_sun_map(setup.scene, frame.a, res)   # noqa: E731
            source, hit = (build(), False) if cache is None else cache.get(
                "shadow_map", (id(setup.scene), light.key(), res), build, keep=setup.scene,
                slot=light.id)
            if hit:
                out.skipped["shadow_map"] = "reused from the frame cache (same light and geometry)"
            clock.lap("shadow_map", source.distance)
            out.stages["shadow_map"] = lambda: np.asarray(source.distance).reshape(1, res, res)
        else:
            out.skipped["shadow_map"] = "rectification='trace' traces the rectified sun rays"
            if settings.skips:
                limit = _slice_gamma_limit(slices, alpha, s1)
        step = chord_step(settings.rectify_step, n) if settings.skips else 1
        rect = rectify_sun(source, frame, slices, n, ds, limit, step)
        clock.lap("rectify", rect.B)
        if source is setup.scene and step > 1:
            out.skipped["sun rays"] = (
                f"{rect.traced} of {rect.n_slices * n} traced: one in {step}, and those "
                "between that may not take the chord of one planar primitive")
        tree = build_tree(rect, leaves_only=settings.traversal == "scan")
        clock.lap("minmax", tree.nodes)
        check_stage_data(settings, rect, tree, slices, alpha, clock, out)
    else:
        out.skipped["shadow_map"] = out.skipped["rectify"] = out.skipped["minmax"] = (
            "the scene has no shape: nothing occludes")
    sigma_s_E, warnings = med.sigma_s * light.intensity, out.warnings

    def inscatter_of(direction, start, depth):      # not holding ``out``: no cycle
        b, a = view_angles(frame, direction)
        return _radiance(frame, slices, rect, tree, setup, med, sigma_s_E, settings, b, a,
                         start, depth, direction, warnings)[0]
    radiance, walked, short, path, rows = _radiance(
        frame, slices, rect, tree, setup, med, sigma_s_E, settings, beta, alpha, t0, t1,
        rays.direction, out.warnings, settings.validate != "off")
    out.inscatter, out.inscatter_of = radiance, inscatter_of
    clock.lap("radiance", radiance)
    if rect is not None and path is not None and settings.validate != "off":
        out.parts["visibility check"] = visibility_check(
            frame, setup, sigma_s_E, radiance, beta, t0, t1, rays.direction, cam.pixel_angle,
            None if walked is None else walked.get("mixed_mass"), path, rows,
            hidden_rays(frame, slices, setup.scene, alpha))
        clock.lap("envelope")
    out.skipped["lowrank"] = ("the sun's kernel has a closed form along each view ray "
                              "(sun_pass): no table")
    if short:
        out.skipped["tree walk"] = (f"{short} of {N} rays: their segment spans fewer than "
                                    f"{SHORT_LEAVES} leaves, visibility traced at "
                                    f"{SHORT_STEPS} points")
    out.per_ray.update(beta=beta, alpha=alpha, gamma_min=t0 * sin_beta(beta), gamma_max=s1,
                       slice=slices.coordinate(alpha))
    out.stages.update(alphas=slices.alphas)
    if walked is not None:
        out.per_ray.update(walked)
        S = slices.count
        nodes = lambda: np.asarray(tree.nodes).reshape(S, 2 * n, 2)   # noqa: E731
        out.stages.update(rectified=lambda: np.asarray(rect.B).reshape(S, n),
                          minmax_min=lambda: nodes()[:, :, 0],
                          minmax_max=lambda: nodes()[:, :, 1])
    out.parts.update(frame=frame, slices=slices, rectified=rect, minmax=tree)
    return out


def visibility_check(frame, setup, sigma_s_E, inscatter, beta, t0, t1, direction,
                     pixel_angle: float, mixed, path: SunPath, rows, hidden=None):
    """The pass's ``inscatter`` on its checked camera rays (``envelope.visibility_rays``)
    against ``sigma_s E rho exp(-sigma_t t0) Int V dH`` over the rays' own shadow rays
    towards the sun (``envelope.visibility_sums`` in ``s = t sin(beta)``; ``H`` of the
    in-scatter's ``path``, whose ray ``rows(i)`` is camera ray i), both with the image's
    near-clip factor ``exp(sigma_t t0)``, as ``VisibilityCheck`` (its floor: SUN_FLOOR x the
    unshadowed ``H(t1)``; ``mixed``: per ray the mass of the leaves where the blended slices
    disagree, a stratum where they are blended, not resolved; None: none; ``hidden``: the
    rays in the arcs of shapes between slices, a stratum, ``epipolar.hidden_rays``)."""
    med = setup.medium
    idx, weight = envelope.visibility_rays(beta, pixel_angle, mixed, hidden)
    b, c0, c1 = (dr.gather(mi.Float, v, idx) for v in (beta, t0, t1))
    w, row = dr.gather(mi.Vector3f, direction, idx), rows(idx)
    sb = sin_beta(b)
    inv = 1.0 / dr.maximum(sb, 1e-30)
    rho = phase_hg(dr.cos(b), med.g)
    dr.eval(b, c0, c1, w, row, sb, inv, rho)     # one kernel (the check's gathers read them)
    gather = lambda ray, v: dr.gather(type(v), v, ray)   # noqa: E731
    sums = envelope.visibility_sums(
        b, c0 * sb, c1 * sb,
        lambda ray, x, on: _visible(setup.scene, frame, gather(ray, w), gather(ray, inv))(x, on),
        lambda ray: _accumulator(path, gather(ray, row), gather(ray, inv)),
        lambda ray, sums: sum(float(k) * v for k, v in zip(sigma_s_E, sums)), 3)
    factor = _factors(sigma_s_E, med.sigma_t, rho, c0)
    fog = c1 > c0                       # a ray without fog has no row of its own in ``path``
    ref, free = ([dr.maximum(f * v, 0.0) for f, v in zip(factor, vs)]
                 for vs in (sums, [dr.select(fog, SUN_FLOOR * h, 0.0)
                                   for h in path.at(c1, row, fog)]))
    span = mi.Float64(dr.select(fog, c0, 0.0))              # no fog: 0, not inf x 0
    ours, ref, floor = (envelope.at_image(v, med.sigma_t, span) for v in (
        dr.gather(mi.Color3f, inscatter, idx), ref, free))
    return envelope.read_visibility(idx, weight, ours, ref, floor)


def _factors(sigma_s_E, sigma_t, rho, t0) -> list:
    """Per channel, ``sigma_s E rho exp(-sigma_t t0)``: what turns the sums of ``H`` into the
    in-scatter of a view ray (the module docstring's ``L_in``)."""
    return [float(k) * rho * dr.exp(-opaque(float(st)) * t0)
            for k, st in zip(sigma_s_E, sigma_t)]


SUN_FLOOR = 1e-2   # visibility_check: the scale's floor, this x the unshadowed in-scatter (a
                   # room lit through its windows is far darker than the sun unshadowed:
                   # sun_room at 4 px / 128 samples, relMSE 8.0e-4, figure 3.5e-5 floored at 1)
FOGLESS_SHARE = 0.125   # rays outside the fog at least this share: the others are compacted


def _radiance(frame, slices, rect, tree, setup, med, sigma_s_E, settings, beta, alpha, t0, t1,
              direction, warnings, checked: bool = False):
    """(in-scatter, walk figures or None, short rays, ``SunPath`` or None, ``rows``) of view
    rays ``direction`` = (beta, alpha) on ``[t0, t1]``: the module docstring's ``L_in``;
    ``warnings`` gets ``sun_path``'s. Walk figures: per ray ``intervals`` (lit runs),
    ``iterations``, ``unfinished``, ``mixed_leaves`` (where the blended slices disagree),
    ``mixed_mass`` (their in-scatter, where not resolved, for ``checked`` rays:
    ``integrate_sun``). With ``Settings.skips``, when at least FOGLESS_SHARE of the rays miss
    the fog (``t1 <= t0``: no in-scatter, 0 in every figure), only the others are integrated
    (gathered, then gathered back: the same values); ``rows(i)``: the path's ray of view
    ray i (UInt32 indices; one that misses the fog has none: no path where none meets it)."""
    N = dr.width(beta)
    fog = t1 > t0
    idx, rows = None, lambda i: i       # noqa: E731
    if settings.skips and dr.count(fog)[0] <= (1 - FOGLESS_SHARE) * N:
        idx = dr.compress(fog)
        if not dr.width(idx):
            return dr.zeros(mi.Color3f, N), None, 0, None, rows
        row = dr.select(fog, dr.prefix_sum(mi.UInt32(fog)), 0)  # a fog ray's place in idx
        rows = lambda i: dr.gather(mi.UInt32, row, i)       # noqa: E731
        beta, alpha, t0, t1 = (dr.gather(mi.Float, v, idx) for v in (beta, alpha, t0, t1))
        direction = dr.gather(mi.Vector3f, direction, idx)
    rho = phase_hg(dr.cos(beta), med.g)
    path = sun_path(setup.volume, med.sigma_t, frame.a, frame.C, direction, t0, t1, rho,
                    warnings, N)
    sums, walk, short, blended = integrate_sun(frame, slices, rect, tree, setup.scene, path,
                                               direction, beta, alpha, t0, t1, settings,
                                               checked)
    factor = _factors(sigma_s_E, med.sigma_t, rho, t0)
    radiance = [dr.maximum(f * v, 0.0) for f, v in zip(factor, sums)]
    if blended is not None:       # the unshadowed in-scatter of the leaves where they disagree
        blended = sum(dr.abs(factor[c] * blended[c]) for c in range(3))
    figures = None if walk is None else dict(
        intervals=mi.UInt32(walk.lit_runs), iterations=mi.UInt32(walk.iterations),
        unfinished=~walk.finished, mixed_leaves=mi.UInt32(walk.mixed),
        **({} if blended is None else {"mixed_mass": blended}))
    if idx is not None:     # back among all N rays: gathered where read (0 outside the fog)
        back = lambda v: dr.gather(type(v), v, row, fog)   # noqa: E731
        radiance = [back(v) for v in radiance]
        figures = None if figures is None else {k: back(v) for k, v in figures.items()}
    return mi.Color3f(*radiance), figures, short, path, rows
