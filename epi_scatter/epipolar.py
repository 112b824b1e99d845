"""Epipolar geometry shared by all stages (DESIGN.md §1).

``C`` camera, ``L`` light, ``D = |L - C|``, axis ``a = (L - C) / D``, frame ``(a, e1, e2)``.
View direction ``w``: ``beta = acos(w.a)`` in [0, pi], slice angle ``alpha = atan2(w.e2, w.e1)``.
Light ray of slice alpha at angle gamma (at L, from L->C): ``d = -cos(gamma) a + sin(gamma) e(alpha)``.
A view-ray point at distance t sees the light under ``gamma = atan2(t sin(beta), D - t cos(beta))``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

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
    ``pi - BETA_GAP`` (the 0/0 limit of DESIGN §2 is taken there). ``alpha`` comes from the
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


@dataclass(frozen=True)
class Slices:
    """Epipolar slices covering the screen: slice i has angle ``alpha0 + (i + 0.5) * dalpha``.

    ``full_circle``: the epipole (or the anti-epipole, light behind the camera) is on screen,
    every alpha occurs and slice indices wrap; otherwise they clamp.
    ``beta_range``: the view angles the screen needs (radians).
    """
    count: int
    alpha0: float
    dalpha: float
    full_circle: bool
    beta_range: tuple[float, float]

    @property
    def alphas(self) -> np.ndarray:
        return self.alpha0 + (np.arange(self.count) + 0.5) * self.dalpha

    def alpha(self, i):
        """Angle of slice (coordinate) ``i`` (Dr.Jit)."""
        return opaque(self.alpha0) + (mi.Float(i) + 0.5) * opaque(self.dalpha)

    def coordinate(self, alpha):
        """Continuous slice coordinate of ``alpha`` (slice i has coordinate i)."""
        rel = alpha - opaque(self.alpha0)
        rel = rel - TWO_PI * dr.floor(rel / TWO_PI)          # [0, 2 pi)
        if not self.full_circle:                               # pixels just before alpha0
            rel = dr.select(rel > opaque(0.5 * (TWO_PI + self.count * self.dalpha)),
                            rel - TWO_PI, rel)
        return rel * opaque(1.0 / self.dalpha) - 0.5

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


def _film_position(camera, direction):
    """Pixel offsets from the film centre of the image of ``direction`` (and whether it is in
    front of the camera); None when the direction is parallel to the film."""
    local = np.linalg.inv(camera.to_world[:3, :3]) @ direction
    if abs(local[2]) < 1e-12:
        return None
    tx = math.tan(math.radians(camera.fov_x) / 2)
    ty = tx * camera.height / camera.width
    return (local[0] / local[2] / tx * camera.width / 2,
            local[1] / local[2] / ty * camera.height / 2, local[2] > 0)


def _on_screen(camera, direction) -> bool:
    """Whether world ``direction`` lies inside the (centred) perspective frustum."""
    p = _film_position(camera, direction)
    return p is not None and p[2] and abs(p[0]) <= camera.width / 2 and abs(p[1]) <= camera.height / 2


MAX_AUTO_SLICES = 8192
GRADIENT_GRID = 9      # film points per axis where the auto slice count measures d alpha / d pixel


def auto_slice_count(frame: Frame, camera, sensor, arc: float, spacing: float) -> int:
    """Slices such that neighbours are at most ``spacing`` pixels apart anywhere on screen:
    ``arc / (spacing * min |grad alpha|)``, the gradient (radians per pixel) measured by
    central differences on a grid of film points that includes the corners (where it is
    smallest when the epipole is at a finite place)."""
    g = np.linspace(0.0, 1.0, GRADIENT_GRID)
    u, v = (a.ravel() for a in np.meshgrid(g, g))
    du, dv = 1.0 / camera.width, 1.0 / camera.height          # one pixel
    pts = [(u + du, v), (u - du, v), (u, v + dv), (u, v - dv)]
    a = [np.arctan2(d @ frame.e2, d @ frame.e1) for d in
         (_film_directions(sensor, *p) for p in pts)]
    wrap = lambda x: (x + math.pi) % TWO_PI - math.pi          # noqa: E731
    grad = np.hypot(wrap(a[0] - a[1]), wrap(a[2] - a[3])) / 2.0
    least = float(grad.min())
    if least <= arc / (spacing * MAX_AUTO_SLICES):
        return MAX_AUTO_SLICES
    return int(min(MAX_AUTO_SLICES, max(16, math.ceil(arc / (spacing * least)))))


def screen_slices(frame: Frame, camera, sensor, count: int | None, spacing: float = 1.0) -> Slices:
    """Slices that cover exactly the screen's range of alpha, and its beta range.

    ``count=None`` chooses it with ``auto_slice_count`` for ``spacing`` pixels."""
    d = _film_border_directions(sensor, max(64, 2 * max(camera.width, camera.height)))
    beta = np.arccos(np.clip(d @ frame.a, -1, 1))
    alpha = np.arctan2(d @ frame.e2, d @ frame.e1)
    epi, anti = _on_screen(camera, frame.a), _on_screen(camera, -frame.a)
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
    count = count or auto_slice_count(frame, camera, sensor, width, spacing)
    return Slices(count, float(start), float(width / count), epi or anti, (beta_lo, beta_hi))
