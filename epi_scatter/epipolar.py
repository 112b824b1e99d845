"""Epipolar geometry shared by all stages (docs/design.md §1).

``C`` camera, ``L`` light, ``D = |L - C|``, axis ``a = (L - C) / D``, frame ``(a, e1, e2)``.
View direction ``w``: ``beta = acos(w.a)`` in [0, pi], slice angle ``alpha = atan2(w.e2, w.e1)``.
Light ray of slice alpha at angle gamma (at L, from L->C): ``d = -cos(gamma) a + sin(gamma) e(alpha)``.
A view-ray point at distance t sees the light under ``gamma = atan2(t sin(beta), D - t cos(beta))``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import drjit as dr
import mitsuba as mi
import numpy as np

from .scene import opaque, vec3

TWO_PI = 2.0 * math.pi
MIN_DISTANCE = 1e-4   # world units: a camera closer than this to the light is "at the light"
BETA_GAP = 1e-6       # radians: view angles are kept this far below pi (the 0/0 limit)


@dataclass(frozen=True)
class Frame:
    """Orthonormal epipolar frame (numpy float64, world units)."""
    C: np.ndarray
    L: np.ndarray
    D: float
    a: np.ndarray
    e1: np.ndarray
    e2: np.ndarray


def make_frame(camera_origin, light_position, forward=(0.0, 0.0, 1.0)) -> Frame:
    """Frame for camera at ``camera_origin`` and light at ``light_position``.

    When the camera sits at the light (D < MIN_DISTANCE) the axis falls back to ``forward``
    (any unit vector works: every view ray then leaves from the light, gamma = pi - beta).
    """
    C = np.asarray(camera_origin, np.float64)
    L = np.asarray(light_position, np.float64)
    D = float(np.linalg.norm(L - C))
    a = (L - C) / D if D >= MIN_DISTANCE else np.asarray(forward, np.float64)
    a = a / np.linalg.norm(a)
    e1, e2 = mi.scalar_rgb.coordinate_system(mi.ScalarVector3f(a))
    return Frame(C, L, max(D, 0.0), a, np.array(e1, np.float64), np.array(e2, np.float64))


def view_angles(frame: Frame, w: mi.Vector3f):
    """(beta, alpha) of unit view directions ``w`` (radians).

    ``beta = 2 atan2(|w - a|, |w + a|)`` (Kahan's angle between unit vectors: float32-accurate
    near 0 and pi, where ``acos(w.a)`` loses half its digits, 3e-4 rad at beta = 0), at most
    ``pi - BETA_GAP`` (the 0/0 limit of docs/design.md §2 is taken there). ``alpha`` comes from the
    part of ``w`` across the axis, read from ``w -+ a`` (the shorter: no cancellation near the
    axis).
    """
    a = vec3(frame.a)
    minus, plus = w - a, w + a
    n_minus, n_plus = dr.norm(minus), dr.norm(plus)
    beta = dr.minimum(2.0 * dr.atan2(n_minus, n_plus), dr.pi - BETA_GAP)
    across = dr.select(n_minus < n_plus, minus, plus)
    alpha = dr.atan2(dr.dot(across, vec3(frame.e2)), dr.dot(across, vec3(frame.e1)))
    return beta, alpha


def sin_beta(beta):
    """``sin(beta)`` consistent with ``dr.pi - beta`` in float32: ``sin(pi - beta)`` for beta
    > pi/2 (float32 pi is 8.7e-8 above pi: ``sin(beta)`` alone is negative at ``beta = dr.pi``
    and has the relative error ``8.7e-8 / (pi - beta)`` against ``dr.pi - beta``)."""
    return dr.sin(dr.minimum(beta, dr.pi - beta))


def gamma_at(beta, t, D):
    """Angle at the light under which a view-ray point at distance ``t`` is seen (t = inf ok):
    ``atan2(t sin beta, (D - t) + 2 t sin^2(beta / 2))`` (``D - t cos beta`` without its
    cancellation for points near the light)."""
    finite = dr.isfinite(t)
    tt = dr.select(finite, t, 1.0)
    g = dr.atan2(tt * sin_beta(beta), (opaque(D) - tt) + 2.0 * tt * dr.square(dr.sin(0.5 * beta)))
    return dr.select(finite, g, dr.pi - beta)


def light_direction(frame: Frame, alpha, gamma) -> mi.Vector3f:
    """Unit direction from L of the light ray (alpha, gamma)."""
    e = dr.cos(alpha) * vec3(frame.e1) + dr.sin(alpha) * vec3(frame.e2)
    return -dr.cos(gamma) * vec3(frame.a) + dr.sin(gamma) * e


def cone_gammas(frame: Frame, alpha, axis, half_angle: float):
    """(lo, hi): the light rays ``(alpha, gamma)``, gamma in [0, pi], within ``half_angle`` of
    the unit ``axis`` have ``gamma`` in [lo, hi] (lo > hi: none). ``axis . d = R cos(gamma -
    phi)`` with ``R cos(phi) = -axis.a``, ``R sin(phi) = axis.e(alpha)``, so they are those
    within ``delta = acos(cos(half_angle) / R)`` of ``phi`` modulo 2 pi: [lo, hi] is the hull
    of that arc's parts in [0, pi]."""
    k = np.asarray(axis, np.float64)
    p = -float(k @ frame.a)
    q = dr.cos(alpha) * float(k @ frame.e1) + dr.sin(alpha) * float(k @ frame.e2)
    R = dr.sqrt(p * p + dr.square(q))
    phi = dr.atan2(q, p)
    c = math.cos(half_angle)
    delta = dr.select(R <= -c, 2.0 * dr.pi, dr.acos(dr.clip(c / dr.maximum(R, 1e-30), -1, 1)))
    delta = dr.select(R <= c, -1.0, delta)          # no direction of the plane is in the cone
    lo, hi = mi.Float(dr.pi), mi.Float(0.0)
    for turn in (-TWO_PI, 0.0, TWO_PI):
        a, b = dr.maximum(phi - delta + turn, 0.0), dr.minimum(phi + delta + turn, dr.pi)
        lo, hi = dr.select(a <= b, dr.minimum(lo, a), lo), dr.select(a <= b, dr.maximum(hi, b), hi)
    return lo, hi


@dataclass(frozen=True)
class Slices:
    """Epipolar slices covering the arc ``[alpha0, alpha0 + width]`` of slice angles.

    The slice coordinate of an angle is ``F(alpha - alpha0) - 0.5``, slice i at coordinate i,
    with ``F`` increasing and piecewise linear from 0 to ``count``: ``knots[k]`` at
    ``width * k / K`` (``K = knots.size - 1``); ``knots = [0, count]`` (``even``) spaces the
    slices evenly, ``width / count`` apart; ``auto_slices`` as densely as the screen needs.
    ``full_circle``: the epipole (or the anti-epipole, light behind the camera) is on screen,
    every alpha occurs and slice indices wrap; otherwise they clamp.
    ``beta_range``: the view angles the screen needs (radians).
    """
    count: int
    alpha0: float
    width: float
    full_circle: bool
    beta_range: tuple[float, float]
    knots: np.ndarray        # (K + 1,) float64

    @classmethod
    def even(cls, count: int, alpha0: float, width: float, full_circle: bool, beta_range):
        """``count`` slices ``width / count`` apart."""
        return cls(count, alpha0, width, full_circle, beta_range, np.array([0.0, count]))

    @property
    def alphas(self) -> np.ndarray:
        """Slice angles (radians, float64): F(alpha - alpha0) = i + 0.5."""
        kn = self.knots
        return self.alpha0 + np.interp(np.arange(self.count) + 0.5, kn,
                                       self.width * np.arange(kn.size) / (kn.size - 1))

    @cached_property
    def _tables(self):
        """Dr.Jit copies: the slice angles, and the knots as pairs (F(k), F(k + 1))."""
        kn = self.knots
        return (mi.Float(self.alphas.astype(np.float32)),
                mi.Float(np.stack([kn[:-1], kn[1:]], 1).ravel().astype(np.float32)))

    def alpha(self, i):
        """Angle of slice ``i`` (Dr.Jit integers)."""
        return dr.gather(mi.Float, self._tables[0], mi.UInt32(i))

    def coordinate(self, alpha):
        """Continuous slice coordinate of ``alpha`` (slice i has coordinate i)."""
        rel = alpha - opaque(self.alpha0)
        rel = rel - TWO_PI * dr.floor(rel / TWO_PI)          # [0, 2 pi)
        if not self.full_circle:                               # pixels just before alpha0
            rel = dr.select(rel > opaque(0.5 * (TWO_PI + self.width)), rel - TWO_PI, rel)
        K = self.knots.size - 1
        t = rel * opaque(K / self.width)
        k = dr.clip(dr.floor(t), 0.0, K - 1.0)
        f0, f1 = dr.gather(mi.Array2f, self._tables[1], mi.UInt32(k))
        return dr.fma(t - k, f1 - f0, f0) - 0.5

    def index(self, i):
        """Valid slice index for an integer coordinate (wraps on the full circle, else clamps).
        The wrap divides in float32 and corrects the remainder in integers (exact; a vector
        integer division by the opaque count would be scalar code)."""
        n, m = opaque(self.count, mi.Int32), mi.Int32(i)
        if self.full_circle:
            q = mi.Int32(dr.floor((mi.Float(m) + 0.5) * opaque(1.0 / self.count)))
            r = m - q * n
            return mi.UInt32(dr.select(r < 0, r + n, dr.select(r >= n, r - n, r)))
        return mi.UInt32(dr.clip(m, 0, n - 1))


HIDDEN_ARCS = 16   # hidden_arcs: at most this many (the widest), merged where they overlap


def hidden_arcs(frame: Frame, slices: Slices, scene) -> np.ndarray:
    """``(start, width)`` (k x 2, radians) of the alpha arcs of the shapes whose bounding boxes
    lie wholly between two neighbouring slices (or between the screen's edge and the nearest
    slice). No slice's light rays meet such a shape, so the rectified map lacks its shadow,
    and that shadow falls on the view rays of the shape's own alphas: every slice plane holds
    the axis, the light or the sun's direction through the camera. A box's arc is the least
    one holding its 8 corners (the extreme azimuths about the axis lie at vertices); a box the
    axis line crosses (an arc of pi or more) is never hidden."""
    shapes = scene.shapes()
    if not shapes:
        return np.zeros((0, 2))
    boxes = [s.bbox() for s in shapes]
    lo, hi = (np.array([tuple(getattr(b, k)) for b in boxes], np.float64) for k in ("min", "max"))
    bits = (np.arange(8)[:, None] >> np.arange(3)) & 1                      # corner k, axis i
    c = np.where(bits, hi[:, None], lo[:, None]) - frame.C                 # (m, 8, 3)
    az = np.sort(np.arctan2(c @ frame.e2, c @ frame.e1) % TWO_PI, axis=1)
    gaps = np.diff(np.concatenate([az, az[:, :1] + TWO_PI], axis=1), axis=1)
    k, rows = gaps.argmax(axis=1), np.arange(len(az))
    start, width = az[rows, (k + 1) % 8], TWO_PI - gaps[rows, k]
    ends = np.sort((slices.alphas - slices.alpha0) % TWO_PI)     # the slices, from alpha0
    r0 = (start - slices.alpha0) % TWO_PI
    j = np.searchsorted(ends, r0)
    nxt = np.where(j < len(ends), ends[np.minimum(j, len(ends) - 1)], ends[0] + TWO_PI)
    seen_by_rays = (r0 <= slices.width) | (r0 + width >= TWO_PI)   # meets the screen's arc
    hidden = (nxt > r0 + width) & seen_by_rays & (width < math.pi)
    return _merged_arcs(start[hidden], width[hidden])


def _merged_arcs(start, width) -> np.ndarray:
    """The arcs ``(start, width)``, those that overlap merged, the HIDDEN_ARCS widest."""
    out = []
    for s, w in sorted(zip(start, width)):
        if out and s <= out[-1][0] + out[-1][1]:
            out[-1][1] = max(out[-1][1], s + w - out[-1][0])
        else:
            out.append([s, w])
    out.sort(key=lambda a: -a[1])
    return np.array(out[:HIDDEN_ARCS], np.float64).reshape(-1, 2)


def hidden_rays(frame: Frame, slices: Slices, scene, alpha) -> mi.Bool | None:
    """Per view ray: whether its ``alpha`` lies in one of the ``hidden_arcs``; None where
    there are none."""
    arcs = hidden_arcs(frame, slices, scene)
    if not len(arcs):
        return None
    out = dr.full(mi.Bool, False, dr.width(alpha))
    for start, width in arcs:
        rel = alpha - opaque(float(start))
        out |= rel - TWO_PI * dr.floor(rel * (1.0 / TWO_PI)) <= opaque(float(width))
    return out


def _film_directions(sensor, u, v) -> np.ndarray:
    """Unit world directions (N x 3) of camera rays through film points (u, v) in [0, 1]^2."""
    p = mi.Point2f(mi.Float(np.asarray(u, np.float32)), mi.Float(np.asarray(v, np.float32)))
    ray, _ = sensor.sample_ray(0.0, 0.0, p, mi.Point2f(0.5))
    d = np.array(ray.d, dtype=np.float64).T
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _film_border_directions(sensor, samples_per_edge: int) -> np.ndarray:
    """Unit world directions of camera rays through points on the film's border."""
    s = np.linspace(0.0, 1.0, samples_per_edge)
    z, o = np.zeros_like(s), np.ones_like(s)
    return _film_directions(sensor, np.concatenate([s, o, s[::-1], z]),
                            np.concatenate([z, s, o, s[::-1]]))


MIN_FILM = 256         # auto slices: spaced as on a film at least this many pixels across
MAX_AUTO_SLICES = 8192
GRADIENT_GRID = 9      # film points per axis (with the border) where |grad alpha| is measured
DENSITY_BINS = 256     # auto slices: bins of the arc, each with its own slice spacing, and
BIN_SLICES = 8         # at least this many slices per bin (as many as evenly spaced ones)


def auto_slices(frame: Frame, camera, sensor, alpha0: float, width: float, full_circle: bool,
                spacing: float):
    """(count, knots) of ``Slices`` such that neighbours are at most ``spacing`` pixels apart
    anywhere on screen, pixels of a film at least ``MIN_FILM`` across (a smaller film keeps
    the angular spacing of that one: a shadow narrower than the slices' spacing falls between
    them whatever the image size; 15 x 22 pixels at 2 px let one through, relMSE 2.6e-4, see
    docs/design.md §1): in bin k of ``DENSITY_BINS`` over the arc, ``F' = 1 / (spacing min
    |grad alpha|)`` slices per radian, the gradient (radians per pixel) measured by central
    differences at film points of the bin (one per pixel along the border, where it is
    smallest along an epipolar line, and a grid inside); the largest of the bin and its neighbours
    (an empty bin: of the nearest measured ones), scaled up to a whole count. Bins hold at
    least ``BIN_SLICES`` evenly spaced slices, so that one slice never spans many bins."""
    n = max(camera.width, camera.height) + 1
    edge = np.linspace(0.0, 1.0, n)
    g = np.linspace(0.0, 1.0, GRADIENT_GRID)
    gu, gv = (a.ravel() for a in np.meshgrid(g, g))
    u = np.concatenate([edge, np.ones(n), edge, np.zeros(n), gu])
    v = np.concatenate([np.zeros(n), edge, np.ones(n), edge, gv])
    px = max(1.0, MIN_FILM / max(camera.width, camera.height))   # pixels of a MIN_FILM film
    du, dv = 1.0 / (px * camera.width), 1.0 / (px * camera.height)  # one such pixel
    pts = [(u, v), (u + du, v), (u - du, v), (u, v + dv), (u, v - dv)]
    d = _film_directions(sensor, *(np.concatenate(c) for c in zip(*pts)))
    a = np.arctan2(d @ frame.e2, d @ frame.e1).reshape(5, -1)
    wrap = lambda x: (x + math.pi) % TWO_PI - math.pi          # noqa: E731
    grad = np.hypot(wrap(a[1] - a[2]), wrap(a[3] - a[4])) / 2.0
    rel = np.mod(a[0] - alpha0, TWO_PI)
    if not full_circle:
        rel = np.where(rel > 0.5 * (TWO_PI + width), rel - TWO_PI, rel)
    dens = 1.0 / (spacing * np.maximum(grad, 1e-12))
    K = int(np.clip(width * dens.max() // BIN_SLICES, 1, DENSITY_BINS))
    b = np.clip((rel / width * K).astype(np.int64), 0, K - 1)
    need = np.zeros(K)
    np.maximum.at(need, b, dens)
    have = np.flatnonzero(need > 0)
    need = np.interp(np.arange(K), have, need[have], period=K if full_circle else None)
    pad = np.concatenate([need[-1:], need, need[:1]]) if full_circle else np.pad(need, 1, "edge")
    need = np.maximum(np.maximum(pad[:-2], pad[2:]), need)
    knots = np.concatenate([[0.0], np.cumsum(need) * (width / K)])
    count = int(min(MAX_AUTO_SLICES, max(16, math.ceil(knots[-1]))))
    return count, knots * (count / knots[-1])


def screen_slices(frame: Frame, camera, sensor, count: int | None, spacing: float = 1.0) -> Slices:
    """Slices that cover exactly the screen's range of alpha, and its beta range.

    ``count=None`` places them with ``auto_slices`` for ``spacing`` pixels, else evenly."""
    d = _film_border_directions(sensor, max(64, 2 * max(camera.width, camera.height)))
    beta = np.arccos(np.clip(d @ frame.a, -1, 1))
    alpha = np.arctan2(d @ frame.e2, d @ frame.e1)
    epi, anti = camera.on_film(frame.a), camera.on_film(-frame.a)
    margin = 1e-3
    beta_lo = 0.0 if epi else max(0.0, beta.min() - margin)
    beta_hi = math.pi if anti else min(math.pi, beta.max() + margin)
    if epi or anti:
        start, width = -math.pi, TWO_PI
    else:
        srt = np.sort(alpha)
        gaps = np.diff(np.concatenate([srt, srt[:1] + TWO_PI]))
        k = int(np.argmax(gaps))                     # the arc not covered follows srt[k]
        start, width = srt[(k + 1) % srt.size] - margin, TWO_PI - gaps[k] + 2 * margin
    full = epi or anti
    if count:
        return Slices.even(count, float(start), float(width), full, (beta_lo, beta_hi))
    count, knots = auto_slices(frame, camera, sensor, start, width, full, spacing)
    return Slices(count, float(start), float(width), full, (beta_lo, beta_hi), knots)
