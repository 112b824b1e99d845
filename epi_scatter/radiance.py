"""Step 5: final radiance per camera ray.

The pixel's slice tree gives the lit gamma intervals of its view ray; each lit interval adds
``sum_m A_m(beta) (G_m(u_b) - G_m(u_a))`` (u = gamma / (pi - beta)), so that

    L_in = sigma_s I (pi - beta) / (D sin beta) * sum_m A_m(beta) * sum_intervals dG_m

and the pixel radiance is ``L_surf + L_in``. The in-scatter is taken from the nearest slice or
blended linearly between the two nearest slices.
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from .epipolar import Frame, Slices, light_direction
from .lowrank import LowRankTables
from .minmax import MinMaxTree, traverse
from .depth import spot_weight
from .rectify import Rectified, occluder_angle
from .shadow_map import trace_distance
from .scene import vec3


@dataclass
class Inscatter:
    """Per camera ray: in-scatter radiance and traversal statistics."""
    radiance: mi.Color3f
    intervals: mi.UInt32     # lit runs found along the ray
    iterations: mi.UInt32    # tree nodes visited
    unfinished: mi.Bool      # traversal stopped by its iteration bound (corrupt tree)
    mixed: mi.UInt32         # leaves along the ray where the two blended slices disagree
    resolved: int            # rays walked again with their own light rays traced


def _lerp_table(table: mi.Float, row: int, n: int, x):
    """Linear interpolation of row ``row`` of a flat table with ``n`` samples, ``x`` in [0, n-1]."""
    x = dr.clip(x, 0.0, n - 1.0)
    i = mi.UInt32(dr.minimum(dr.floor(x), n - 2.0))
    f = x - mi.Float(i)
    v0 = dr.gather(mi.Float, table, row * n + i)
    v1 = dr.gather(mi.Float, table, row * n + i + 1)
    return dr.fma(f, v1 - v0, v0)


def _packed(G: np.ndarray):
    """G (C, r, n_u) as packets: per channel and u sample i, ``G(i)`` then ``G(i+1)``, each
    padded to a multiple of 4 ranks, so that one lerp reads 2 packets of 4 per block of ranks."""
    C, r, nu = G.shape
    blocks = -(-r // 4)
    pad = np.zeros((C, nu + 1, 4 * blocks), np.float32)
    pad[:, :nu, :r] = np.moveaxis(G, 1, 2)
    pad[:, nu, :r] = G[:, :, -1]
    pairs = np.stack([pad[:, :nu], pad[:, 1:]], axis=2)          # (C, nu, 2, 4 blocks)
    return mi.Float(pairs.reshape(-1)), blocks


def integrate(frame: Frame, slices: Slices, rect: Rectified, tree: MinMaxTree,
              tables: LowRankTables, sigma_s_I: np.ndarray, beta, alpha, gamma_min, gamma_max,
              interpolate: bool = True, scene=None, light=None) -> Inscatter:
    """In-scatter of view rays (beta, alpha) over the segment ``[gamma_min, gamma_max]`` (radians).

    With ``scene`` and ``light`` (and ``interpolate``), the rays along which the two blended
    slices disagree (an edge that runs between two slices, as the edges of shafts do) are
    walked a second time, and each leaf where the slices disagree takes the visibility of
    the ray's own light ray at the leaf centre (traced): such an edge is then placed
    exactly instead of blended.
    """
    C, r = tables.channels, tables.rank
    nu = tables.G.shape[2]
    G, blocks = _packed(tables.G)
    A = mi.Float(tables.A.reshape(-1).astype(np.float32))

    def walk(beta, alpha, gamma_min, gamma_max, exact: bool):
        inv_span = 1.0 / dr.maximum(dr.pi - beta, 1e-7)

        def accumulate(acc, gamma, coeff, active):      # acc_m += coeff * G_m(u(gamma))
            x = dr.clip(gamma * inv_span * (nu - 1), 0.0, nu - 1.0)
            i = mi.UInt32(dr.minimum(dr.floor(x), nu - 2.0))
            f = x - mi.Float(i)
            out = list(acc)
            for c in range(C):
                for b in range(blocks):
                    g0 = dr.gather(mi.Array4f, G, ((c * nu + i) * 2) * blocks + b, active)
                    g1 = dr.gather(mi.Array4f, G, ((c * nu + i) * 2 + 1) * blocks + b, active)
                    for q in range(min(4, r - 4 * b)):
                        m = c * r + 4 * b + q
                        out[m] = dr.select(active, dr.fma(coeff, dr.fma(f, g1[q] - g0[q], g0[q]), out[m]), out[m])
            return tuple(out)

        def resolve(gamma, active):              # weight of the view ray's own light ray
            d = light_direction(frame, alpha, gamma)
            lit = beta < occluder_angle(frame, trace_distance(scene, frame.L, d, active), gamma)
            return dr.select(lit, spot_weight(light, d), 0.0)

        s = slices.coordinate(alpha)
        if interpolate:
            s0 = dr.floor(s)
            picks = [(slices.index(mi.Int32(s0)), 1.0 - (s - s0)),
                     (slices.index(mi.Int32(s0) + 1), s - s0)]
        else:
            picks = [(slices.index(mi.Int32(dr.floor(s + 0.5))), mi.Float(1.0))]
        acc = tuple(dr.zeros(mi.Float, dr.width(beta)) for _ in range(C * r))
        return traverse(tree, rect, picks, beta, gamma_min, gamma_max, acc, accumulate,
                        resolve if exact else None)

    rays = (beta, alpha, gamma_min, gamma_max)
    first = walk(*rays, False)
    acc, intervals, iterations, finished = first.acc, first.lit_runs, first.iterations, first.finished
    resolved = 0
    if interpolate and scene is not None:       # walk the rays with disagreement again, exactly
        idx = dr.compress(first.mixed > 0)
        resolved = dr.width(idx)
        if resolved:
            again = walk(*(dr.gather(mi.Float, v, idx) for v in rays), True)
            for a, a2 in zip(acc, again.acc):
                dr.scatter(a, a2, idx)
            dr.scatter(intervals, again.lit_runs, idx)
            dr.scatter(iterations, dr.gather(mi.UInt32, iterations, idx) + again.iterations, idx)
            dr.scatter(finished, again.finished, idx)
    unfinished = ~finished
    fb = (beta - tables.beta0) / tables.dbeta
    nb = tables.A.shape[2]
    total = [sum(_lerp_table(A, c * r + m, nb, fb) * acc[c * r + m] for m in range(r)) for c in range(C)]
    if C == 1:
        total = total * 3
    pre = (dr.pi - beta) / (frame.D * dr.maximum(dr.sin(beta), 1e-12)) if frame.D > 0 else mi.Float(0.0)
    k = mi.Color3f(*total) * pre
    radiance = dr.maximum(k * vec3(sigma_s_I, mi.Color3f), 0.0)
    return Inscatter(radiance, intervals, iterations, unfinished, first.mixed, resolved)



