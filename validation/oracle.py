"""Deterministic single-scattering oracle: the noise-free per-pixel reference (docs/design.md §5).

For every camera ray (Mitsuba's own sensor rays, so the near/far clip and the pixel mapping are
exactly those of volpath) the oracle computes

* the **in-scatter** by quadrature in the angle ``gamma`` at the light (docs/design.md §1-§2) -- the
  change of variable ``t -> gamma`` *is* equiangular sampling, so the integrand is smooth and
  bounded -- with ``steps`` midpoints over ``[0, gamma_max]``::

      L_in = sigma_s I / (D sin beta) * sum_j rho(beta + gamma_j) exp(-sigma_t (t_j + d_j'))
                                        * V(x_j) * w_spot(x_j) * dgamma

  ``t_j = D sin(gamma_j) / sin(beta + gamma_j)``, ``d_j = D sin(beta) / sin(beta + gamma_j)``,
  ``x_j = o + t_j w``, ``d_j' = d_j (1 - eps)`` (see below); ``V`` is exact
  (``scene.ray_test`` from ``x_j`` to the light) and ``w_spot`` the spot light's angular
  falloff (``Light.falloff``, linear in the angle);
* the **surface** term of the first hit: ``exp(-sigma_t t_s) * f_r cos * I w_spot / d^2 *
  exp(-sigma_t d (1 - eps)) * V`` with ``f_r cos`` from the Mitsuba BSDF itself.

``D``, ``beta`` and ``t`` are measured from the camera ray's origin ``o`` (Mitsuba moves it by
the near clip) and ``gamma_max = gamma(beta, min(t_surface, ray.maxt))`` (``ray.maxt`` is the far
clip, where volpath stops too; ``pi - beta`` in the limit of an infinite far clip).

HG convention (checked against Mitsuba's ``hg`` plugin in ``tests/test_oracle.py``): the
scattering angle ``theta = beta + gamma`` is the angle between the view direction ``w`` and the
direction from the medium point to the light, so ``theta = 0`` is light coming straight at the
camera, i.e. forward scattering, the peak of ``rho`` for ``g > 0``.  In Mitsuba's terms
``cos(theta) = -dot(mei.wi, wo)`` (``wi`` points back to the camera, ``wo`` to the light).

**Mitsuba's shadow-ray epsilon.** Mitsuba's shadow rays (``Interaction.spawn_ray_to``) end
``ShadowEpsilon = 8.94e-4`` (relative) short of the light, and volpath's transmittance estimate
covers only that shortened segment: its light-path transmittance is ``exp(-sigma_t d (1 - eps))``,
not ``exp(-sigma_t d)`` -- a relative excess of about ``sigma_t d * 8.9e-4`` (0.25 % in the
red channel of ``chromatic_back``, where the physical oracle was found darker than volpath by
that amount; on a single ray with sigma_t = 2 at distance 1 from a point light: -0.26 %,
z = -7.5, with 67 M samples; +0.01 %, z = 0.5, with the epsilon and 268 M other samples). The
oracle follows Mitsuba by default (``shadow_epsilon=None``); ``shadow_epsilon=0`` gives the
physical integral of docs/design.md §2. The camera segment ``exp(-sigma_t t)`` is not affected.

``subpixels = n`` averages an ``n x n`` grid of stratified (cell-centre) positions per pixel,
which integrates the same pixel footprint as volpath with the ``box`` filter; ``n = 1`` is the
pixel-centre image. The surface term may use a finer grid (``surface_subpixels``, two rays per
sample), and ``refine`` recomputes the pixels whose sub-samples are not close to a plane, or
whose neighbours the planes do not predict (edges, shadow boundaries, also an edge that runs
between the sub-samples along a pixel border), with a Fibonacci lattice of many more points
(see ``render_oracle`` and ``refine_flags``). All the per-step work runs in one symbolic ``dr.while_loop`` per launch;
sums are float64 (geometry, phase and transmittance in float64, ray tracing in float32).

A ray whose centre passes exactly through the light (``sin beta = 0``) has an infinite
in-scatter; ``sin beta`` is clamped to ``1e-12`` there (such pixels are "light core" pixels,
excluded from statistical comparisons, see ``validation.agreement``).

``inscatter_brute_force`` is an independent numpy quadrature in ``t`` (no visibility) next to
the fast one, for the tests.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import epi_scatter  # noqa: F401  (selects LLVM and the Mitsuba variant before drjit)
import drjit as dr
import mitsuba as mi
import numpy as np

from epi_scatter.scene import SceneSetup

DEFAULT_STEPS = 1024
#: largest number of lanes (rays) of one launch; each lane holds a few dozen float64 values
MAX_LANES = 1 << 20
#: the shadow ray from a medium point stops this fraction short of the light
SHADOW_SHORTEN = 1e-4
SIN_BETA_MIN = 1e-12
#: relative deviation of a pixel's sub-samples from a plane above which ``refine`` recomputes it
REFINE_TOL = 0.02


@dataclass(frozen=True)
class OracleImages:
    """Oracle radiance, HxWx3 float32 each: ``full = inscatter + surface``."""
    full: np.ndarray
    inscatter: np.ndarray
    surface: np.ndarray
    steps: int
    subpixels: int            # in-scatter grid per pixel (n x n)
    surface_subpixels: int    # surface-term grid per pixel
    refine: int
    refine_tol: float
    shadow_epsilon: float     # light-path transmittance over (1 - eps) d, see module doc
    refined_pixels: dict      # term -> number of pixels recomputed on the fine grid
    seconds: float


def mitsuba_shadow_epsilon() -> float:
    """Mitsuba's ``math::ShadowEpsilon`` (8.94e-4 in single precision), see module docstring."""
    return float(mi.math.ShadowEpsilon)


def hg_phase(cos_theta, g: float):
    """Henyey-Greenstein ``rho(theta)`` (1/sr); ``theta = 0`` forward. numpy or Dr.Jit input."""
    if g == 0.0:
        return cos_theta * 0.0 + 1.0 / (4.0 * math.pi)
    denom = 1.0 + g * g - 2.0 * g * cos_theta
    if isinstance(denom, np.ndarray) or np.isscalar(denom):
        return (1.0 - g * g) / (4.0 * math.pi * denom * np.sqrt(denom))
    return (1.0 - g * g) / (4.0 * math.pi * denom * dr.sqrt(denom))


def subpixel_offsets(n: int) -> list[tuple[float, float]]:
    """Cell centres of an ``n x n`` grid in the unit pixel, row-major."""
    if n < 1:
        raise ValueError(f"subpixels must be >= 1, got {n}")
    c = [(i + 0.5) / n for i in range(n)]
    return [(ox, oy) for oy in c for ox in c]


def fibonacci_nearest(n: int) -> int:
    """The Fibonacci number (>= 2) nearest to ``n`` (the larger one on a tie)."""
    a, b = 1, 2
    while b < n:
        a, b = b, a + b
    return a if a >= 2 and n - a < b - n else b


def lattice_offsets(n_points: int) -> np.ndarray:
    """Fibonacci lattice of ``n_points`` (a Fibonacci number) points in the unit pixel.

    ``x_i = (i + 1/2) / N``, ``y_i = ((i F' mod N) + 1/2) / N`` with ``F'`` the previous
    Fibonacci number: a rank-1 lattice whose projections on both axes are the ``N`` midpoints,
    so an edge along a pixel row or column is integrated to within ``1 / (2N)`` of its jump
    (an ``n x n`` grid: ``1 / (2n)``) -- the refinement grid of ``render_oracle``.
    """
    a, b = 1, 1
    while b < n_points:
        a, b = b, a + b
    if b != n_points:
        raise ValueError(f"lattice_offsets: {n_points} is not a Fibonacci number")
    i = np.arange(n_points)
    return np.column_stack([(i + 0.5) / n_points, ((i * a) % n_points + 0.5) / n_points])


def camera_rays(setup: SceneSetup, pixels, ox, oy):
    """Sensor rays through the points ``(x + ox, y + oy)`` (pixel units) of pixels ``pixels``.

    ``pixels``: flat indices ``i = y * W + x`` (``y = 0`` is the top row of ``mi.render``'s
    image); ``ox``, ``oy``: offsets in ``[0, 1)``, arrays of the same length (numpy).
    """
    W, H = setup.camera.width, setup.camera.height
    pixels = np.asarray(pixels, dtype=np.int64)
    px = (pixels % W + np.asarray(ox, np.float64)) / W
    py = (pixels // W + np.asarray(oy, np.float64)) / H
    sensor = setup.scene.sensors()[0]
    n = len(pixels)
    ray, _ = sensor.sample_ray(dr.zeros(mi.Float, n), dr.full(mi.Float, 0.5, n),
                               mi.Point2f(mi.Float(px.astype(np.float32)),
                                          mi.Float(py.astype(np.float32))),
                               mi.Point2f(0.5, 0.5))
    return ray


def _spot_weight(light, cos_axis):
    """Dr.Jit version of ``Light.falloff`` (linear in the angle from the axis)."""
    if light.kind == "point":
        return cos_axis * 0.0 + 1.0
    theta = dr.acos(dr.clip(cos_axis, -1.0, 1.0))
    return dr.clip((light.cutoff - theta) / (light.cutoff - light.beam_width), 0.0, 1.0)


def _trace(setup: SceneSetup, ray, steps, want_surface=True, want_inscatter=True,
           shadow_epsilon=0.0, halo_radius=None):
    """In-scatter and surface radiance (lists of 3 Float64 arrays) of the rays ``ray``.

    ``halo_radius`` (per ray, radians; None: point samples): a ray that passes within it of
    the light stands for its whole sample cell, approximated by a disk of that radius, so its
    halo factor ``1 / sin(beta)`` takes the disk average ``2 / radius``."""
    scene, light, med = setup.scene, setup.light, setup.medium
    F64, V3d = mi.Float64, mi.Vector3d
    Lp = [float(v) for v in light.position]
    L64 = V3d(*Lp)
    Lf = mi.Point3f(*Lp)
    I = [float(v) for v in light.intensity]
    sig_t = [float(v) for v in med.sigma_t] if med is not None else [0.0, 0.0, 0.0]
    sig_s = [float(v) for v in med.sigma_s] if med is not None else [0.0, 0.0, 0.0]
    grey = sig_t[0] == sig_t[1] == sig_t[2]
    axis = V3d(*[float(v) for v in light.axis]) if light.kind == "spot" else None

    si = scene.ray_intersect(ray)
    hit = si.is_valid()
    t_max = F64(dr.select(hit, si.t, ray.maxt))

    # --- surface term ------------------------------------------------------------------------
    surface = [F64(0.0)] * 3
    if want_surface and any(v > 0 for v in I):
        to_l = V3d(L64 - V3d(si.p))
        dist = dr.norm(to_l)
        wo = to_l / dist
        vis = hit & ~scene.ray_test(si.spawn_ray_to(Lf), hit)
        bsdf = si.bsdf(ray)
        f = bsdf.eval(mi.BSDFContext(), si, si.to_local(mi.Vector3f(wo)), vis)
        w_spot = _spot_weight(light, dr.dot(-wo, axis)) if axis is not None else F64(1.0)
        t_s = F64(si.t)
        geo = dr.select(vis, w_spot / dr.square(dist), 0.0)
        tau_s = t_s + dist * (1.0 - shadow_epsilon)
        surface = [F64(f[c]) * I[c] * geo * dr.exp(-sig_t[c] * tau_s) for c in range(3)]

    inscatter = [F64(0.0)] * 3
    if (not want_inscatter or med is None or not any(s > 0 for s in sig_s)
            or not any(v > 0 for v in I)):
        return inscatter, surface

    # --- in-scatter: midpoint quadrature in gamma ---------------------------------------------
    o = V3d(ray.o)
    w = dr.normalize(V3d(ray.d))
    ol = L64 - o
    D = dr.norm(ol)
    a = ol / D
    cos_b = dr.dot(w, a)
    sin_b = dr.norm(dr.cross(w, a))
    beta = dr.atan2(sin_b, cos_b)
    sin_b = dr.maximum(sin_b, SIN_BETA_MIN)
    gamma_max = dr.atan2(t_max * sin_b, D - t_max * cos_b)
    n_steps = dr.opaque(mi.UInt32, steps)
    dg = gamma_max / F64(n_steps)
    g = med.g if med is not None else 0.0
    ray_time, ray_wav = ray.time, ray.wavelengths

    def body(j, a0, a1, a2):
        gam = (F64(j) + 0.5) * dg
        s_g, c_g = dr.sin(gam), dr.cos(gam)
        s_bg = sin_b * c_g + cos_b * s_g        # sin(beta + gamma) from the clamped sin(beta):
        t = D * s_g / s_bg                      # stays > 0 at beta = pi (ray away from L)
        x = o + w * t
        d_l = D * sin_b / s_bg
        xf = mi.Point3f(x)
        to_l = Lf - xf
        df = dr.norm(to_l)
        vis = ~scene.ray_test(mi.Ray3f(xf, mi.Vector3f(to_l / df), df * (1.0 - SHADOW_SHORTEN),
                                         ray_time, ray_wav))
        k = hg_phase(cos_b * c_g - sin_b * s_g, g)
        if axis is not None:
            k *= _spot_weight(light, dr.dot(x - L64, axis) / d_l)
        k = dr.select(vis, k, 0.0)
        tau = t + d_l * (1.0 - shadow_epsilon)
        if grey:
            e = k * dr.exp(-sig_t[0] * tau)
            return j + 1, a0 + e, a1 + e, a2 + e
        return (j + 1, a0 + k * dr.exp(-sig_t[0] * tau), a1 + k * dr.exp(-sig_t[1] * tau),
                a2 + k * dr.exp(-sig_t[2] * tau))

    zero = dr.zeros(F64, dr.width(D))
    state = (dr.zeros(mi.UInt32, dr.width(D)), zero, F64(zero), F64(zero))
    _, a0, a1, a2 = dr.while_loop(state, lambda j, *_: j < n_steps, body,
                                  label="oracle_inscatter")
    halo = 1.0 / sin_b
    if halo_radius is not None:
        halo = dr.select(beta < halo_radius, 2.0 / halo_radius, halo)
    scale = dg * halo / D
    inscatter = [acc * (sig_s[c] * I[c]) * scale for c, acc in enumerate((a0, a1, a2))]
    return inscatter, surface


def render_oracle(setup: SceneSetup, steps: int = DEFAULT_STEPS, subpixels: int = 1,
                  surface_subpixels: int | None = None, refine: int = 1,
                  refine_tol: float = REFINE_TOL, shadow_epsilon: float | None = None,
                  progress: bool = False, max_lanes: int = MAX_LANES,
                  halo: str = "point") -> OracleImages:
    """Oracle images of ``setup``.

    ``subpixels = n``: the in-scatter of a pixel is the average over an ``n x n`` grid of
    cell-centre rays (1: pixel centres); the surface term uses ``surface_subpixels`` (default
    ``n``; it costs two rays per sample, so a finer grid is cheap). ``refine = r > 1``: a pixel
    whose sub-sample values of one term deviate from their least-squares plane over the pixel
    (which the grid average integrates exactly), or whose neighbour the planes do not predict,
    by more than ``refine_tol`` times the pixel's value (see ``refine_flags``) -- an edge, a
    shadow boundary, the light's halo -- is recomputed for that term with the Fibonacci
    lattice of about ``(n r)^2`` points (``lattice_offsets``, ``fibonacci_nearest``: rows and
    columns resolved to ``1 / N`` instead of ``1 / (n r)``, so that an edge along a pixel row,
    common in these scenes, is not missed between grid rows). Deterministic.
    ``halo = "cell"`` (sub-pixel renders): the sample whose ray passes within its cell's radius
    of the light carries the cell average of the light's ``1 / beta`` halo instead of its point
    value, which is unbounded (``_trace``); "point": every sample is a point value.
    """
    if halo not in ("point", "cell"):
        raise ValueError(f"halo must be 'point' or 'cell', got {halo!r}")
    n_surf = subpixels if surface_subpixels is None else surface_subpixels
    for name, val in (("steps", steps), ("subpixels", subpixels), ("refine", refine),
                      ("surface_subpixels", n_surf)):
        if int(val) != val or val < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {val}")
    if refine > 1 and min(subpixels, n_surf) < 2:
        raise ValueError("refine needs a sub-pixel grid of at least 2 x 2 to judge a pixel")
    eps = mitsuba_shadow_epsilon() if shadow_epsilon is None else float(shadow_epsilon)
    W, H = setup.camera.width, setup.camera.height
    pixels = np.arange(W * H)
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(desc="oracle rays", unit="ray", unit_scale=True, total=0)
    images, refined = {}, {}
    for term, n in (("surface", n_surf), ("inscatter", subpixels)):
        img, resid, slope = _average(setup, steps, eps, pixels, subpixel_offsets(n), term,
                                     bar, max_lanes, halo_cells=halo == "cell")
        refined[term] = 0
        if refine > 1:
            flag = refine_flags(img.reshape(H, W, 3), resid.reshape(H, W, 3),
                                slope.reshape(H, W, 2, 3), refine_tol).ravel()
            sel = pixels[flag]
            refined[term] = int(sel.size)
            if sel.size:
                offs = lattice_offsets(fibonacci_nearest((n * refine) ** 2))
                img[sel] = _average(setup, steps, eps, sel, offs, term, bar, max_lanes,
                                    want_residual=False, halo_cells=halo == "cell")[0]
        images[term] = img.reshape(H, W, 3)
    if bar is not None:
        bar.close()
    ins, srf = images["inscatter"], images["surface"]
    return OracleImages(full=(ins + srf).astype(np.float32), inscatter=ins.astype(np.float32),
                        surface=srf.astype(np.float32), steps=steps, subpixels=subpixels,
                        surface_subpixels=n_surf, refine=refine, refine_tol=refine_tol,
                        shadow_epsilon=eps,
                        refined_pixels=refined, seconds=time.perf_counter() - t0)


def refine_flags(img, resid, slope, tol):
    """HxW bool: pixels the sub-pixel grid may have integrated badly.

    ``img`` HxWx3 pixel means, ``resid`` HxWx3 largest deviation of a pixel's sub-samples from
    their least-squares plane, ``slope`` HxWx2x3 that plane's x and y gradients (per pixel).
    A pixel is flagged when (a) ``resid > tol * max(value, floor)`` (an edge or a strong
    curvature inside the pixel) or (b) the planes of two 4-neighbours, extrapolated by one
    pixel, both miss the other pixel's value by more than that (an edge that passes between
    the sub-samples near the common border, invisible inside either pixel: both are flagged).
    ``floor = 1e-3`` times the 99th percentile of ``img``.
    """
    floor = 1e-3 * float(np.percentile(img, 99))
    thr = tol * np.maximum(img, floor)
    flag = np.any(resid > thr, axis=-1)
    for axis in (1, 0):                                # x neighbours, then y neighbours
        sl = slope[..., 0 if axis == 1 else 1, :]
        lo = [slice(None)] * 2
        hi = [slice(None)] * 2
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        lo, hi = tuple(lo), tuple(hi)
        t = np.maximum(thr[lo], thr[hi])
        bad = np.any((np.abs(img[hi] - img[lo] - sl[lo]) > t)
                     & (np.abs(img[lo] - img[hi] + sl[hi]) > t), axis=-1)
        flag[lo] |= bad
        flag[hi] |= bad
    return flag


def _average(setup, steps, eps, pixels, offsets, term, bar, max_lanes, want_residual=True,
             halo_cells=False):
    """Mean over the sub-pixel points ``offsets`` of one term ("surface" or "inscatter") for the
    flat pixel indices ``pixels``, the largest deviation of the sub-samples from their
    least-squares plane (the midpoint rule's blind spot), each (len(pixels), 3), and that
    plane's x and y slopes per pixel, (len(pixels), 2, 3); float64."""
    offs = np.asarray(offsets, dtype=np.float64)
    n_sub = len(offs)
    X = np.column_stack([np.ones(n_sub), offs - 0.5])     # planes over the pixel
    X_pinv = np.linalg.pinv(X)
    k = len(pixels)
    mean, resid, slope = np.zeros((k, 3)), np.zeros((k, 3)), np.zeros((k, 2, 3))
    per = max(1, max_lanes // n_sub)  # pixels per launch; lanes are (pixel, sub-sample) pairs
    for p0 in range(0, k, per):
        pix = pixels[p0:p0 + per]
        m = len(pix)
        lane_off = np.tile(offs, (m, 1))
        ray = camera_rays(setup, np.repeat(pix, n_sub), lane_off[:, 0], lane_off[:, 1])
        radius = None
        if halo_cells and n_sub > 1:             # cell of n_sub samples in a pixel, as a disk
            cam = setup.camera
            side = 2 * math.tan(math.radians(cam.fov_x) / 2) / cam.width   # at the film centre
            fwd = mi.Vector3f(*(float(v) for v in cam.to_world[:3, 2]))
            cz = dr.dot(dr.normalize(ray.d), fwd)
            radius = mi.Float64(side * dr.square(cz) / math.sqrt(math.pi * n_sub))
        ins, srf = _trace(setup, ray, steps, term == "surface", term == "inscatter", eps, radius)
        res = srf if term == "surface" else ins
        dr.eval(res)
        vals = np.stack([_np(c, m * n_sub) for c in res], -1).reshape(m, n_sub, 3)
        mean[p0:p0 + m] = vals.mean(1)
        if want_residual and n_sub > 3:
            coef = np.matmul(X_pinv, vals)                  # (m, 3 coefficients, 3 channels)
            resid[p0:p0 + m] = np.abs(vals - np.matmul(X, coef)).max(1)
            slope[p0:p0 + m] = coef[:, 1:]
        if bar is not None:
            bar.total += m * n_sub
            bar.update(m * n_sub)
    return mean, resid, slope


def _np(x, count):
    a = np.asarray(x.numpy(), dtype=np.float64)
    return np.broadcast_to(a, (count,)) if a.size == 1 else a


# ------------------------------------------------------------------------------------------------
# Brute force (numpy, no visibility) for the tests
# ------------------------------------------------------------------------------------------------

def inscatter_brute_force(origin, direction, t_max, light_pos, intensity, sigma_t, sigma_s,
                          g=0.0, falloff=None, n=200_000):
    """In-scatter of one ray by a fine composite Gauss-Legendre quadrature *in t* (numpy).

    ``L = Integral_0^t_max sigma_s I w(x) rho / |x - L|^2 exp(-sigma_t (t + |x - L|)) dt`` with
    ``x = o + t w``, no occlusion. The panels are graded geometrically around the point of
    closest approach to the light (the peak of the integrand). ``falloff(cos_axis)`` is the spot
    weight of the unit direction from the light to ``x`` given as a function of that direction
    (``None`` for a point light). Returns RGB (3,) float64.
    """
    o = np.asarray(origin, np.float64)
    w = np.asarray(direction, np.float64)
    w = w / np.linalg.norm(w)
    Lp = np.asarray(light_pos, np.float64)
    sig_t = np.broadcast_to(np.asarray(sigma_t, np.float64), (3,))
    sig_s = np.broadcast_to(np.asarray(sigma_s, np.float64), (3,))
    I = np.broadcast_to(np.asarray(intensity, np.float64), (3,))
    tc = float(np.clip(np.dot(Lp - o, w), 0.0, t_max))
    b = max(float(np.linalg.norm(Lp - (o + tc * w))), 1e-12)
    if not np.isfinite(t_max):
        t_max = tc + b + 60.0 / max(float(sig_t.min()), 1e-300)
    # breakpoints: tc +- b * 2^k, clipped to [0, t_max]
    ks = b * 2.0 ** np.arange(-6, 60)
    pts = np.concatenate([[0.0, t_max, tc], tc - ks, tc + ks])
    pts = np.unique(np.clip(pts, 0.0, t_max))
    per = max(8, n // max(len(pts) - 1, 1))
    xg, wg = np.polynomial.legendre.leggauss(min(per, 200))
    reps = max(1, per // len(xg))
    total = np.zeros(3)
    for lo, hi in zip(pts[:-1], pts[1:]):
        if hi <= lo:
            continue
        sub = np.linspace(lo, hi, reps + 1)
        for s0, s1 in zip(sub[:-1], sub[1:]):
            t = 0.5 * (s1 - s0) * xg + 0.5 * (s1 + s0)
            x = o + t[:, None] * w
            v = Lp - x
            d = np.linalg.norm(v, axis=1)
            cos_th = (v @ w) / d
            f = hg_phase(cos_th, g) / d ** 2
            if falloff is not None:
                f = f * falloff(-v / d[:, None])
            att = np.exp(-np.outer(t + d, sig_t))
            total += 0.5 * (s1 - s0) * ((wg * f) @ att)
    return sig_s * I * total


# ------------------------------------------------------------------------------------------------
# Command line
# ------------------------------------------------------------------------------------------------

def main(argv=None) -> int:
    """``python -m validation.oracle SCENE.xml --out DIR [...]``: oracle EXRs + JSON."""
    import argparse
    import json
    import os
    import sys

    from epi_scatter.exr import write_exr
    from epi_scatter.scene import SceneError, load_scene

    ap = argparse.ArgumentParser(prog="python -m validation.oracle",
                                 description="Deterministic single-scattering oracle images.")
    ap.add_argument("scene", help="Mitsuba scene XML")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--steps", type=int, default=DEFAULT_STEPS)
    ap.add_argument("--subpixels", type=int, default=1, help="n: n x n rays per pixel")
    ap.add_argument("--surface-subpixels", type=int, help="grid of the surface term")
    ap.add_argument("--refine", type=int, default=1, help="finer grid factor at edges")
    ap.add_argument("--physical", action="store_true",
                    help="no Mitsuba shadow epsilon (exact exp(-sigma_t d))")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    try:
        setup = load_scene(args.scene, res=args.res)
        img = render_oracle(setup, args.steps, args.subpixels, args.surface_subpixels,
                            args.refine, shadow_epsilon=0.0 if args.physical else None,
                            progress=not args.quiet)
    except (SceneError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stem = os.path.splitext(os.path.basename(args.scene))[0]
    os.makedirs(args.out, exist_ok=True)
    meta = {k: getattr(img, k) for k in ("steps", "subpixels", "surface_subpixels", "refine",
                                         "refine_tol", "shadow_epsilon", "refined_pixels",
                                         "seconds")}
    for term in ("full", "inscatter"):
        write_exr(os.path.join(args.out, f"{stem}_oracle_{term}.exr"), getattr(img, term),
                  stem=stem, quantity=f"oracle {term}")
    with open(os.path.join(args.out, f"{stem}_oracle.json"), "w") as f:
        json.dump(dict(meta, scene=os.path.basename(args.scene), resolution=[args.res] * 2), f,
                  indent=2)
    print(f"{stem}: oracle in {img.seconds:.1f} s")
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(main())
