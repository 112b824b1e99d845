"""Step 5a: in-scatter at epipolar samples, interpolated to the camera rays (Chen et al. 2011).

Light shafts run along the epipolar lines (they radiate from the light's image), so along a
slice the in-scatter changes slowly except where the depth jumps. Samples sit on the slices
themselves (no blending between slices) at view angles ``betas[j]``, on every slice; only the
samples that some ray needs (the 4 around it) are traced (their depth) and integrated. A ray
takes the bilinear blend of its 4 samples' interval sums ``sum dG_m`` and applies its own
``A_m(beta)`` and halo factor (``radiance.combine``), where the samples stand for it
(``interpolate``: away from the light, no depth edge between them that would move more than
``tolerance`` of its lit length, and values that differ by at most ``tolerance`` along and
across the slices); every other ray is integrated itself (``radiance.integrate``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from .epipolar import BETA_GAP, Frame, Slices, gamma_at
from .lowrank import LowRankTables, kernel_terms
from .radiance import Inscatter, combine, halo
from .scene import divide, opaque, vec3
from .volume import fog_segment


HALO_ROWS = 4.0   # b / step of ``SampleGrid``: rows are finer within a few steps of the light
HALO_GUARD = 2.0  # rays closer to the light (or its opposite) than this many row spacings are
                  # integrated themselves (``interpolate``): there the value changes on the
                  # scale of beta (pi - beta)
VALUE_FLOOR = 1e-3  # of the largest sample value: differences below it are resolved


@dataclass(frozen=True)
class SampleGrid:
    """Samples ``[slice i, row j]`` at (slice angle of i, ``betas[j]``), flattened
    ``i * rows + j``. Row coordinate of a view angle: ``x = (f(beta) - f(betas[0])) / h``,
    ``f(beta) = beta + b ln((1 + beta / eps) / (1 + (pi - beta) / eps))``: row spacing
    ``h / f'(beta)``, ``h`` far from the light and from the opposite direction, down to about
    ``h eps / b`` at them (where the in-scatter changes on the scale of beta, or pi - beta)."""
    betas: np.ndarray    # (rows,) radians
    h: float
    b: float
    eps: float

    @property
    def rows(self) -> int:
        return self.betas.size

    def row(self, beta):
        """Continuous row coordinate of ``beta`` (Dr.Jit or numpy)."""
        f0 = _row_map(self.betas[:1], self.b, self.eps)[0]
        if isinstance(beta, mi.Float):         # the grid's scalars as opaque values
            b, eps, f0, h = (opaque(v) for v in (self.b, self.eps, f0, self.h))
            return (_row_map(beta, b, eps) - f0) / h
        return (_row_map(beta, self.b, self.eps) - f0) / self.h


def _row_map(beta, b: float, eps: float):
    """``f(beta)`` of ``SampleGrid`` (Dr.Jit or numpy)."""
    log = dr.log if isinstance(beta, mi.Float) else np.log
    return beta + b * log((1.0 + beta / eps) / (1.0 + (dr.pi - beta) / eps))


def sample_grid(slices: Slices, camera, spacing: float) -> SampleGrid:
    """Rows over the slices' beta range (at least 2; up to ``pi - BETA_GAP``, as view angles),
    ``spacing`` pixels apart (``spacing * camera.pixel_angle`` radians) far from the light,
    ``spacing / (1 + 4 HALO_ROWS)`` at it."""
    lo, hi = float(slices.beta_range[0]), min(float(slices.beta_range[1]), math.pi - BETA_GAP)
    step = spacing * camera.pixel_angle
    b, eps = HALO_ROWS * step, step / 4.0
    f = lambda x: _row_map(x, b, eps)               # noqa: E731
    rows = max(2, math.ceil((f(hi) - f(lo)) / step) + 1)
    h = (f(hi) - f(lo)) / (rows - 1)
    target = f(lo) + h * np.arange(rows)
    a, c = np.full(rows, lo), np.full(rows, hi)
    for _ in range(32):      # bisection (f is increasing) to 2^-32 of the range: below float32
        m = 0.5 * (a + c)
        low = f(m) < target
        a, c = np.where(low, m, a), np.where(low, c, m)
    betas = 0.5 * (a + c)
    betas[0], betas[-1] = lo, hi
    return SampleGrid(betas, float(h), b, eps)


def ray_corners(grid: SampleGrid, slices: Slices, beta, alpha):
    """The 4 samples around each ray and their bilinear weights: [(sample index, weight)],
    those on the ray's first slice first; and the row spacing there (radians). The first
    row's index on each slice, the two fractions and the spacing are evaluated (``needed_samples``
    and ``interpolate`` both read them); the weights and second rows are formed where read."""
    rows = opaque(grid.rows, mi.UInt32)             # the frame's row count (not a literal)
    x = dr.clip(grid.row(beta), 0.0, mi.Float(rows) - 1.0)
    j0 = mi.UInt32(dr.minimum(dr.floor(x), mi.Float(rows) - 2.0))
    fb = x - mi.Float(j0)
    betas = mi.Float(grid.betas.astype(np.float32))
    spacing = dr.gather(mi.Float, betas, j0 + 1) - dr.gather(mi.Float, betas, j0)
    s = slices.coordinate(alpha)
    i0 = dr.floor(s)
    fs = s - i0
    r0, r1 = (slices.index(mi.Int32(i)) * rows + j0 for i in (i0, i0 + 1))   # clamp or wrap
    dr.eval(r0, r1, fs, fb, spacing)        # one kernel (each later use would redo them)
    return [(r0, (1.0 - fs) * (1.0 - fb)), (r0 + 1, (1.0 - fs) * fb), (r1, fs * (1.0 - fb)),
            (r1 + 1, fs * fb)], spacing


def needed_samples(grid: SampleGrid, slices: Slices, corners) -> mi.UInt32:
    """The grid indices of the samples that some ray reads (its ``ray_corners``), ascending."""
    flag = dr.zeros(mi.UInt32, slices.count * grid.rows)
    for idx, _ in corners[0][0::2]:   # rows j0 of both slices (j0 <= rows - 2)
        dr.scatter(flag, 1, idx)
    at = dr.arange(mi.UInt32, dr.width(flag))
    flag |= dr.gather(mi.UInt32, flag, at - 1, at > 0)   # and the rows j0 + 1 after them
    return dr.compress(flag > 0)


@dataclass
class SampleRays:
    """View rays of the samples ``index`` (flattened grid indices, of ``grid_size``)."""
    index: mi.UInt32
    grid_size: int
    beta: mi.Float
    alpha: mi.Float
    gamma_min: mi.Float
    gamma_max: mi.Float      # NaN: the direction is not in front of the camera


def trace_samples(scene: mi.Scene, frame: Frame, camera, near: float, far: float,
                  grid: SampleGrid, slices: Slices, index: mi.UInt32, volume=None) -> SampleRays:
    """Trace the view rays of the samples ``index`` as the perspective camera would: from the
    near clip ``near / z`` to the first hit or the far clip ``far / z`` (z: the direction's
    component along the camera's forward axis), the part inside the fog ``volume`` where there
    is one (``volume.fog_segment``); gamma at both ends (``epipolar.gamma_at``)."""
    i, j = divide(index, grid.rows, slices.count * grid.rows)
    alpha = slices.alpha(i)
    beta = dr.gather(mi.Float, mi.Float(grid.betas.astype(np.float32)), j)
    across = dr.cos(alpha) * vec3(frame.e1) + dr.sin(alpha) * vec3(frame.e2)
    w = dr.cos(beta) * vec3(frame.a) + dr.sin(beta) * across
    fwd = camera.to_world[:3, 2] / np.linalg.norm(camera.to_world[:3, 2])
    z = dr.dot(w, vec3(fwd))
    ahead = z > 1e-3
    zz = dr.select(ahead, z, 1.0)
    start, end = near / zz, far / zz
    ray = mi.Ray3f(vec3(frame.C, mi.Point3f) + w * start, w, end - start, 0.0, [])
    pi = scene.ray_intersect_preliminary(ray, coherent=True, active=ahead)   # slice order
    depth = start + dr.select(pi.is_valid(), pi.t, end - start)
    start, depth = fog_segment(volume, frame.C, w, start, depth)
    gmin, gmax = gamma_at(beta, start, frame.D), gamma_at(beta, depth, frame.D)
    gmax = dr.select(ahead, gmax, dr.nan)
    gmin = dr.select(ahead, gmin, gmax)
    dr.eval(beta, alpha, gmin, gmax)
    return SampleRays(index, slices.count * grid.rows, beta, alpha, gmin, gmax)


def interpolate(rays: SampleRays, at: Inscatter, value: mi.Float, rates, corners, beta,
                gamma_min, gamma_max, tolerance: float):
    """(sums, unfinished, intervals, valid) per ray: the bilinear blend of its 4 samples'
    ``at.sums``, whether one of their walks was unfinished, their most lit intervals, and
    whether the samples stand for the ray (``corners``: ``ray_corners``). They do
    - at least ``HALO_GUARD`` row spacings from beta = 0 and pi;
    - where the two rows of each slice, and the two slices of each row, differ in ``value``
      (the samples' halo-free in-scatter) by at most ``tolerance`` of the larger (floor:
      ``VALUE_FLOOR`` of the largest sample): the change along the slice is resolved (a dense
      medium, a coarse grid), and so is the change across (a shadow edge between the slices);
    - where the ray's ``gamma_min`` and ``gamma_max`` differ from the blend of the samples'
      (a depth edge between them; a NaN sample never passes) by at most ``tolerance`` of the
      blended lit length ``Int w dgamma``, and by at most what changes the value by
      ``tolerance`` of it (``|dgamma| rate <= tolerance value``; ``rates``: the samples' value
      per radian of gamma at their two ends, from the unshadowed kernel).
    The samples' fields are packed side by side (``4 * blocks`` floats per sample, at its grid
    index: only the needed ones are written), so that a corner reads them with ``blocks``
    packet gathers.
    """
    blended = [*at.sums, rays.gamma_min, rays.gamma_max, at.lit_length, *rates, value]
    nb = len(blended)                 # then FLAGS = 2 intervals + unfinished
    VALUE, FLAGS = nb - 1, nb
    flags = 2 * at.intervals + mi.UInt32(at.unfinished)
    fields = blended + [mi.Float(flags)]
    blocks = -(-len(fields) // 4)
    fields += [mi.Float(0.0)] * (4 * blocks - len(fields))
    n = dr.width(rays.index)
    packed = dr.empty(mi.Float, 4 * blocks * rays.grid_size)   # the corners' entries written
    base = rays.index * blocks
    for b in range(blocks):
        dr.scatter(packed, mi.Array4f(*fields[4 * b:4 * b + 4]), base + b)
    floor = dr.max(value) * VALUE_FLOOR if n else mi.Float(0.0)   # on the device: no wait
    out = [dr.zeros(mi.Float, dr.width(beta)) for _ in range(nb)]
    unfinished, most = mi.Bool(False), mi.UInt32(0)
    corners, spacing = corners
    valid = dr.minimum(beta, dr.pi - beta) >= HALO_GUARD * spacing
    values = []
    for q, (pos, weight) in enumerate(corners):
        got = [v for b in range(blocks) for v in dr.gather(mi.Array4f, packed, pos * blocks + b)]
        flags = mi.UInt32(got[FLAGS])
        # corners: (first slice, row j0), (first, j0 + 1), (second, j0), (second, j0 + 1)
        for other in ([q - 1] if q % 2 else []) + ([q - 2] if q >= 2 else []):
            a, c = values[other], got[VALUE]
            valid &= dr.abs(a - c) <= tolerance * dr.maximum(a, c) + floor
        for k in range(nb):
            out[k] += weight * got[k]
        unfinished |= (flags & 1) != 0
        most = dr.maximum(most, flags >> 1)
        values.append(got[VALUE])
    *sums, blend_gmin, blend_gmax, blend_lit, rate_min, rate_max, blend_value = out
    for miss, rate in ((dr.abs(blend_gmin - gamma_min), rate_min),
                       (dr.abs(blend_gmax - gamma_max), rate_max)):  # False for NaN
        valid &= (miss <= tolerance * blend_lit) & (miss * rate <= tolerance * blend_value)
    return tuple(sums), unfinished, most, valid


def sampled_inscatter(frame: Frame, tables: LowRankTables, sigma_s_I, sigma_t, g: float,
                      samples: SampleRays, corners, integrate_rays, beta, alpha, gamma_min,
                      gamma_max, tolerance: float, beta_min: float) -> Inscatter:
    """In-scatter of the rays (beta, alpha, gamma_min, gamma_max): from the blend of their
    samples' sums (``interpolate``; ``corners``: ``ray_corners``) and their own
    ``A_m(beta)`` (``radiance.combine``) where valid, integrated per ray elsewhere.

    ``integrate_rays(beta, alpha, gamma_min, gamma_max, interpolate=<setting>) -> Inscatter``
    integrates rays (the samples, on their slices: ``interpolate=False``); ``sigma_t`` (RGB)
    and ``g``: the medium the tables were built for (the kernel at the samples' ends,
    ``lowrank.kernel_terms``).
    Interpolated rays report ``iterations = mixed = 0`` (and ``mixed_mass``), their samples'
    most ``intervals`` and whether one of their samples' walks was ``unfinished``.
    """
    at = integrate_rays(samples.beta, samples.alpha, samples.gamma_min, samples.gamma_max,
                        interpolate=False)
    value = (at.radiance[0] + at.radiance[1] + at.radiance[2]) / halo(frame, samples.beta,
                                                                        beta_min)
    sigma_t_D = [float(v) * frame.D for v in sigma_t]
    shift = None if tables.start is None else tables.start.shift(samples.beta)   # as the tables
    rates = [sum(float(w) * k for w, k in
                 zip(sigma_s_I, kernel_terms(samples.beta, end, sigma_t_D, g, shift=shift)))
             for end in (samples.gamma_min, samples.gamma_max)]
    sums, unfinished, intervals, valid = interpolate(
        samples, at, value, rates, corners, beta, gamma_min, gamma_max, tolerance)
    N = dr.width(beta)
    fields = [combine(frame, tables, sigma_s_I, beta, sums, beta_min), intervals,
              dr.zeros(mi.UInt32, N), unfinished, dr.zeros(mi.UInt32, N)]
    dr.eval(fields, valid)                  # one kernel: the blends share their gathers
    rest = dr.compress(~valid)
    resolved = closed = 0
    blended = None
    if dr.width(rest):
        sub = integrate_rays(*(dr.gather(mi.Float, v, rest) for v in
                               (beta, alpha, gamma_min, gamma_max)))
        if sub.mixed_mass is not None:
            blended = dr.zeros(mi.Float, N)
            fields.append(blended)
        for dst, src in zip(fields, (sub.radiance, sub.intervals, sub.iterations,
                                     sub.unfinished, sub.mixed, sub.mixed_mass)):
            dr.scatter(dst, src, rest)
        resolved, closed = sub.resolved, sub.closed_form
    dr.eval(fields)
    return Inscatter(*fields[:5], resolved, closed, sampled=valid,
                     samples=dr.width(samples.index), mixed_mass=blended)
