"""Step 5: final radiance per camera ray.

The pixel's slice tree gives the lit gamma intervals of its view ray; each lit interval adds
``sum_m A_m(beta) (G_m(u_b) - G_m(u_a))`` (u = gamma / (pi - beta)), so that

    L_in = sigma_s I (pi - beta) / (D sin beta) * sum_m A_m(beta) * sum_intervals dG_m

and the pixel radiance is ``L_surf + L_in``. The in-scatter is taken from the nearest slice or
blended linearly between the two nearest slices; where two blended slices disagree, the ray's
own light rays decide (``correct_edges``).
"""
from __future__ import annotations

import functools

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from .epipolar import Frame, Slices, light_direction, sin_beta
from .lowrank import LowRankTables, phase_hg
from .minmax import MinMaxTree, fold_records, record, scan, traverse
from .rectify import Rectified, occluder_angle
from .shadow_map import trace_distance
from .scene import opaque, recurring, vec3


@dataclass
class Inscatter:
    """Per camera ray: in-scatter radiance and traversal statistics."""
    radiance: mi.Color3f
    intervals: mi.UInt32     # lit runs found along the ray
    iterations: mi.UInt32    # tree nodes visited
    unfinished: mi.Bool      # traversal stopped by its iteration bound (corrupt tree)
    mixed: mi.UInt32         # leaves along the ray where the two blended slices disagree
    resolved: int            # rays whose disagreeing leaves were traced (correct_edges)
    closed_form: int = 0     # rays not traversed: their slices' roots are uniform
    sampled: mi.Bool | None = None   # taken from epipolar samples (``epipolar_sampling``)
    samples: int = 0         # epipolar samples integrated for them
    lit_length: mi.Float | None = None     # Int w dgamma over the segment (radians)
    sums: tuple | None = None   # sum_intervals dG_m per [channel, rank] (``combine``)
    mixed_mass: mi.Float | None = None     # blended, not resolved: the unshadowed in-scatter
                                           # of the leaves where they disagree (``mixed_sums``)


def _packed(tables: LowRankTables, name: str):
    """Table ``name`` ("A" or "G", (C, r, n)) of ``tables`` as packets: per channel and
    sample i, ``T(i)`` then ``T(i+1)``, each padded to a multiple of 4 ranks, so that one lerp
    reads 2 packets of 4 per block of ranks (``_lerp``). Returns (packets, blocks, n), made
    once per tables object (``tables.packets``: the stages of a frame, and the frames that
    reuse the tables, read the same upload)."""
    if name not in tables.packets:
        T = getattr(tables, name)
        C, r, n = T.shape
        blocks = -(-r // 4)
        pad = np.zeros((C, n + 1, 4 * blocks), np.float32)
        pad[:, :n, :r] = np.moveaxis(T, 1, 2)
        pad[:, n, :r] = T[:, :, -1]
        pairs = np.stack([pad[:, :n], pad[:, 1:]], axis=2)          # (C, n, 2, 4 blocks)
        tables.packets[name] = mi.Float(pairs.reshape(-1)), blocks, n
    return tables.packets[name]


def _lerp(packed, c: int, ranks: int, x, active=True) -> list:
    """``T_m(x)`` of channel ``c`` for the ranks ``m < ranks``, linear between the samples of
    a ``_packed`` table, ``x`` in samples (clamped to [0, n-1])."""
    table, blocks, n = packed
    x = dr.clip(x, 0.0, n - 1.0)
    i = mi.UInt32(dr.minimum(dr.floor(x), n - 2.0))
    f = x - mi.Float(i)
    out = []
    for b in range(-(-ranks // 4)):
        v0 = dr.gather(mi.Array4f, table, ((c * n + i) * 2) * blocks + b, active)
        v1 = dr.gather(mi.Array4f, table, ((c * n + i) * 2 + 1) * blocks + b, active)
        out += [dr.fma(f, v1[q] - v0[q], v0[q]) for q in range(min(4, ranks - 4 * b))]
    return out


AT_LIGHT_NODES = 128   # Gauss-Legendre nodes in log t for a camera at the light


def inscatter_at_light(light, medium, direction, t_start, t_end):
    """In-scatter when the camera sits at the light (D -> 0, where the epipolar frame has no
    axis): every view ray is a light ray and lit up to its own hit, the light scatters back
    (theta = pi), so ``L_in = sigma_s I w(dir) rho(pi) Int_t0^t1 exp(-2 sigma_t t) / t^2 dt``,
    integrated by Gauss-Legendre in ``s = log t`` (a smooth integrand). Returned times
    ``exp(sigma_t t0)`` (the view attenuation counted from the ray's start, ``LightPass.offset``
    = t0), which keeps it in float32's range however thick the medium in front."""
    x, wts = np.polynomial.legendre.leggauss(AT_LIGHT_NODES)
    s0, s1 = dr.log(t_start), dr.log(t_end)
    half, mid = 0.5 * (s1 - s0), 0.5 * (s1 + s0)
    sig = vec3(medium.sigma_t, mi.Color3f)
    total = dr.zeros(mi.Color3f, dr.width(t_start))
    for xi, wi in zip(x, wts):
        t = dr.exp(mid + half * float(xi))
        total += float(wi) * dr.exp(-sig * (2.0 * t - t_start)) / t   # e^{-2 sigma t} / t^2 dt/ds
    return total * half * phase_hg(-1.0, medium.g) * light.weight(direction) * vec3(
        medium.sigma_s * light.intensity, mi.Color3f)


UNIFORM_SHARE = 0.125   # skip_uniform: smallest share of uniform rays for the closed-form path
RECORD_RUNS = 4   # runs of disagreeing leaves per ray that are corrected (the rest: blend)
RECORD_RUNS_EDGES = 8   # the same for a light whose weight has edges (a texture's)
WALKERS = {"tree": traverse, "scan": scan}   # Settings.traversal: min-max trees, or leaf scan


def _accumulator(tables: LowRankTables, beta):
    """``accumulate(acc, gamma, coeff, active)``: acc_m += coeff * G_m(gamma / (pi - beta)),
    for the kept ranks of each channel (``tables.ranks``; G of row beta with ``tables.start``)."""
    C, r = tables.channels, tables.rank
    G = _packed(tables, "G")
    inv_span = 1.0 / dr.maximum(dr.pi - beta, 1e-7)
    row = None if tables.start is None else tables.start.row(beta)   # once, not per read

    def accumulate(acc, gamma, coeff, active):
        x = tables.u_index(gamma * inv_span, beta, row)
        out = list(acc)
        for c in range(C):
            for q, g in enumerate(_lerp(G, c, tables.ranks[c], x, active)):
                out[c * r + q] = dr.select(active, dr.fma(coeff, g, out[c * r + q]), out[c * r + q])
        return tuple(out)
    return accumulate


def _picks(slices: Slices, alpha, interpolate: bool):
    """[(slice index, weight), ...] of each ray: the nearest slice, or the two around it."""
    s = slices.coordinate(alpha)
    if not interpolate:
        return [(slices.index(mi.Int32(dr.floor(s + 0.5))), mi.Float(1.0))]
    s0 = dr.floor(s)
    return [(slices.index(mi.Int32(s0)), 1.0 - (s - s0)), (slices.index(mi.Int32(s0) + 1), s - s0)]


SHORT_LEAVES = 4   # rays whose segment spans fewer leaves than this: visibility traced instead
SHORT_STEPS = 16   # ... at this many midpoints of the segment (``short_segments``)


def short_segments(frame: Frame, tables: LowRankTables, light, scene, beta, alpha, gamma_min,
                   gamma_max):
    """Sums of rays whose segment ``[gamma_min, gamma_max]`` spans fewer than SHORT_LEAVES
    leaves, from their own light rays: ``sum_j V_j w_j (G(u_j+1) - G(u_j))`` over SHORT_STEPS
    equal parts, ``V_j``, ``w_j`` traced at the part's centre. One leaf of the rectified map
    holds one B for its light rays, and where B changes across the leaf as fast as beta does
    (near the light's image, an occluder between camera and light makes B grow like gamma)
    the leaf's B alone would light a ray that is shadowed all along (a light hidden behind a
    wall leaked into the pixels around its image); the parts place such an edge to 1/16 of
    the segment instead of to a leaf."""
    accumulate = _accumulator(tables, beta)
    step = (gamma_max - gamma_min) * (1.0 / SHORT_STEPS)

    def part(j, acc):                       # one Dr.Jit loop: the parts traced once
        x = mi.Float(j)
        lit, w = own_light_ray(frame, scene, light, beta, alpha, gamma_min + (x + 0.5) * step)
        w = dr.select(lit, w, 0.0)
        return j + 1, accumulate(accumulate(acc, gamma_min + (x + 1.0) * step, w, True),
                                 gamma_min + x * step, -w, True)
    return dr.while_loop((mi.UInt32(0), _zeros(tables.channels * tables.rank, dr.width(beta))),
                         lambda j, acc: j < SHORT_STEPS, part, label="short_segments")[1]


def short_rays(rect: Rectified, gamma_min, gamma_max):
    """The rays whose segment spans fewer than SHORT_LEAVES leaves (``short_segments``)."""
    return (gamma_max > gamma_min) & (gamma_max - gamma_min < opaque(SHORT_LEAVES * rect.dgamma))


def own_light_ray(frame: Frame, scene, light, beta, alpha, gamma, active=True):
    """(lit, weight) of the view ray (beta, alpha)'s own light ray at ``gamma``: traced, lit
    where the camera sees its first hit under an angle above beta; the light's weight of it."""
    d = light_direction(frame, alpha, gamma)
    lit = beta < occluder_angle(frame, trace_distance(scene, frame.L, d, active), gamma)
    return lit, light.weight(d)


def correct_edges(rect: Rectified, picks, run_start, run_length, beta, gamma_min, gamma_max,
                  visible, accumulate, sums: int):
    """Per ray, the change of the traversal's ``sums`` when every leaf of the runs
    ``[run_start, run_start + run_length)`` (where the blended slices disagree) takes the
    visibility of the ray's own light ray at the leaf centre instead of the blend:
    ``sum_leaves delta (F(hi) - F(lo))``, ``delta = w_exact - w_blend``, F the antiderivative
    of ``accumulate`` (the tables' G for the point lights). ``visible(gamma, active)``: (lit,
    weight) of the rays' own light ray at ``gamma`` (``own_light_ray``).

    One iteration per traced leaf: the light rays of every other leaf of a run (offsets 0, 2,
    4, ..., and its last leaf) are traced; the leaf between two traced ones takes their
    visibility where they agree, else its own ray is traced too (a shadow narrower than a
    leaf between two lit ones is missed, as ``rectify``'s chords may miss one). Along leaves
    that touch, the terms telescope: the loop records ``(gamma, coeff)`` only where delta
    changes or a chain of touching leaves starts or ends (at most 2 per leaf),
    ``fold_records`` sums them."""
    dg, n, N = opaque(rect.dgamma), rect.n_gamma, dr.width(beta)
    points = [dr.select(length > 0, (length + 2) // 2, 0) for length in run_length]
    total, leaves = sum(points, mi.UInt32(0)), sum(run_length, mi.UInt32(0))
    base = dr.prefix_sum(2 * leaves)
    size = int(dr.sum(2 * leaves)[0]) if N else 0
    records = [dr.empty(mi.Float, recurring(size)) for _ in range(2)]

    def at_leaf(leaf, active):
        """The ray's own light ray at the centre of ``leaf``: whether it is lit, its weight."""
        return visible((mi.Float(leaf) + 0.5) * dg, active)

    def span(leaf):
        glo = dr.maximum(mi.Float(leaf) * dg, gamma_min)
        ghi = dr.minimum(mi.Float(leaf + 1) * dg, gamma_max)
        return glo, ghi, ghi > glo

    def leaf_delta(leaf, lit, w, active):
        """``w_exact - w_blend`` at ``leaf``."""
        blend = mi.Float(0.0)
        for i, weight in picks:
            b = dr.gather(mi.Float, rect.B, i * n + leaf, active)
            lw = dr.gather(mi.Float, rect.weight, i * n + leaf, active) if rect.weight is not None else 1.0
            blend += dr.select(b > beta, weight * lw, 0.0)
        return dr.select(lit, w, 0.0) - blend

    def emit(glo, ghi, active, delta, count, d_prev, hi_prev):
        touch = glo == hi_prev
        close = active & ~touch & (d_prev != 0)          # the previous chain ends at hi_prev
        record(records, base + count, hi_prev, d_prev, close)
        count += mi.UInt32(close)
        coeff = dr.select(touch, d_prev, 0.0) - delta    # -delta G(lo) (+ d_prev G(lo))
        opened = active & (coeff != 0)
        record(records, base + count, glo, coeff, opened)
        count += mi.UInt32(opened)
        return count, dr.select(active, delta, d_prev), dr.select(active, ghi, hi_prev)

    def cond(t, count, d_prev, hi_prev, lit_prev, known):
        return t < total

    def body(t, count, d_prev, hi_prev, lit_prev, known):
        k, start, length, first = mi.UInt32(0), mi.UInt32(0), mi.UInt32(0), mi.UInt32(0)
        for s, r, p in zip(run_start, run_length, points):
            here = (t >= first) & (t < first + p)
            k = dr.select(here, t - first, k)
            start, length = dr.select(here, s, start), dr.select(here, r, length)
            first += p
        x = dr.minimum(2 * k, length - 1)                # offset of the traced leaf
        glo, ghi, active = span(start + x)
        lit, w = at_leaf(start + x, active)
        mid = (k > 0) & (x == 2 * k)                     # a leaf between it and the last one
        m_glo, m_ghi, m_active = span(start + x - 1)
        m_active &= mid
        guess = known & (lit_prev == lit) & active
        m_lit, m_w = at_leaf(start + x - 1, m_active & ~guess)
        m_lit = dr.select(guess, lit, m_lit)
        state = (count, d_prev, hi_prev)
        m_delta = leaf_delta(start + x - 1, m_lit, m_w, m_active)
        state = emit(m_glo, m_ghi, m_active, m_delta, *state)
        state = emit(glo, ghi, active, leaf_delta(start + x, lit, w, active), *state)
        return (t + 1, *state, lit, active)

    zero, false = dr.zeros(mi.Float, N), dr.full(mi.Bool, False, N)
    state = (dr.zeros(mi.UInt32, N), dr.zeros(mi.UInt32, N), zero, mi.Float(zero), false,
             mi.Bool(false))
    _, count, d_prev, hi_prev, *_ = dr.while_loop(state, cond, body, label="correct_edges")
    dr.eval(count, d_prev, hi_prev, records)
    acc = fold_records(_zeros(sums, N), accumulate, records, base, count, "correct_edges_fold")
    return accumulate(acc, hi_prev, d_prev, d_prev != 0)


def uniform_rays(tree: MinMaxTree | None, picks, beta):
    """Per ray, from the roots of its slices' trees: (lit, dark, w) = every slice is lit over
    the whole tree (``min > beta``, and one weight where the light has weights) / every slice
    is shadowed (``max <= beta``); ``w`` the blended weight of the lit ones (1 without
    weights). ``tree=None``: no occluder, every ray is lit."""
    if tree is None:
        return (dr.full(mi.Bool, True, dr.width(beta)), dr.full(mi.Bool, False, dr.width(beta)),
                1.0)
    lit, dark = mi.Bool(True), mi.Bool(True)
    w = 1.0 if tree.weights is None else mi.Float(0.0)
    for i, weight in picks:
        root = i * (2 * tree.n_leaves) + 1
        bmin, bmax = dr.gather(mi.Array2f, tree.nodes, root)
        lit &= bmin > beta
        dark &= bmax <= beta
        if tree.weights is not None:
            wmin, wmax = dr.gather(mi.Array2f, tree.weights, root)
            lit &= wmin == wmax
            w += weight * wmin
    return lit, dark, w


def halo(frame: Frame, beta, beta_min: float):
    """``(pi - beta) / (D sin beta)`` (1 / world units): 1/sin(beta) is the physical halo of a
    point light; a ray through the light itself (beta < beta_min) gets the value at beta_min
    instead of infinity."""
    return (dr.pi - beta) * opaque(1.0 / frame.D) / sin_beta(dr.maximum(beta, beta_min))


def _zeros(count: int, width: int):
    return tuple(dr.zeros(mi.Float, width) for _ in range(count))


def spread(values, idx, width: int) -> list:
    """``values`` of the rays ``idx`` (a ``dr.compress``) at their places among ``width``
    rays, 0 elsewhere (evaluated first: the scatters' target size is a literal)."""
    dr.eval(values)
    out = [dr.zeros(mi.Float, recurring(width)) for _ in values]
    for dst, src in zip(out, values):
        dr.scatter(dst, src, idx)
    dr.eval(out)
    at = dr.arange(mi.UInt32, width)
    return [dr.gather(mi.Float, v, at) for v in out]


def mixed_sums(walk, rect: Rectified, picks, gamma_min, gamma_max, accumulate,
               sums: int) -> tuple:
    """Per ray, ``sum_runs w (F(hi) - F(lo))`` (``accumulate``, a ``sums``-tuple) over the
    walk's recorded runs of leaves where the two blended slices disagree, each clipped to the
    ray's ``[gamma_min, gamma_max]``, ``w`` the larger of the two slices' weights at the run's
    middle leaf (``picks``; 1 without weights): the sums of the in-scatter that the blend may
    get wrong there (a ray along a shadow's edge), by which the visibility check draws rays."""
    acc, dg = _zeros(sums, dr.width(gamma_min)), opaque(rect.dgamma)
    for start, length in zip(walk.run_start, walk.run_length):
        lo = dr.clip(mi.Float(start) * dg, gamma_min, gamma_max)
        hi = dr.clip(mi.Float(start + length) * dg, gamma_min, gamma_max)
        on = (length > 0) & (hi > lo)
        w = 1.0
        if rect.weight is not None:
            mid = start + length // 2
            w = functools.reduce(dr.maximum, [dr.gather(mi.Float, rect.weight, i * rect.n_gamma
                                                        + mid, on) for i, _ in picks])
        acc = accumulate(accumulate(acc, hi, w, on), lo, -w, on)
    return acc


def integrate(frame: Frame, slices: Slices, rect: Rectified | None, tree: MinMaxTree | None,
              tables: LowRankTables, sigma_s_I: np.ndarray, beta, alpha, gamma_min, gamma_max,
              interpolate: bool = True, scene=None, light=None,
              beta_min: float = 1e-6, skip_uniform: bool = True,
              traversal: str = "tree", mixed_mass: bool = False) -> Inscatter:
    """In-scatter of view rays (beta, alpha) over the segment ``[gamma_min, gamma_max]`` (radians).

    ``beta_min``: the halo factor ``1 / sin(beta)`` is evaluated at ``max(beta, beta_min)``.
    ``traversal``: a key of ``WALKERS``; "scan" reads only the tree's leaf level (so it needs
    ``skip_uniform=False``: the roots are not built).

    With ``scene`` and ``light`` (and ``interpolate``), the leaves where the two blended slices
    disagree (an edge that runs between two slices, as the edges of shafts do) take the
    visibility of the ray's own light ray (``correct_edges``, on the rays that have such
    leaves only): the edge is then placed exactly instead of blended.

    ``skip_uniform``: rays whose slices' roots are uniform (``uniform_rays``) take the closed
    form, ``G(u_max) - G(u_min)`` when lit and nothing when shadowed, and are not traversed
    (``iterations`` = 0); the same sums as the traversal, which takes the root whole. Taken
    when at least ``UNIFORM_SHARE`` of the rays are uniform (the walk would spend one
    iteration on each; compacting the others costs gathers and scatters of every ray).
    ``rect = tree = None``: no occluder (requires ``skip_uniform``).
    ``mixed_mass`` (blended slices, no ``scene``): ``Inscatter.mixed_mass``, the unshadowed
    in-scatter (channels summed) of the leaves where they disagree (``mixed_sums``).
    """
    C, r = tables.channels, tables.rank
    N = dr.width(beta)
    K = 0
    mixed_mass = mixed_mass and interpolate and scene is None and rect is not None
    if interpolate and (scene is not None or mixed_mass):
        K = RECORD_RUNS_EDGES if rect is not None and rect.weight_edges else RECORD_RUNS
    uniform = None
    if skip_uniform:
        lit, dark, w = uniform_rays(tree, _picks(slices, alpha, interpolate), beta)
        uniform = lit | dark
        if tree is not None and dr.count(uniform)[0] < UNIFORM_SHARE * N:
            uniform = None                       # too few: the compaction would cost more
    if uniform is not None:
        whole = lit & (gamma_max > gamma_min)
        accumulate = _accumulator(tables, beta)
        acc = accumulate(accumulate(_zeros(C * r, N), gamma_max, w, whole), gamma_min, -w, whole)
        todo = dr.compress(~uniform)
        dr.eval(acc, todo)
    elif tree is None:
        raise ValueError("integrate: tree=None (no occluder) needs skip_uniform=True")
    else:
        whole, acc, todo, w = dr.full(mi.Bool, False, N), _zeros(C * r, N), None, 1.0
    intervals, iterations = mi.UInt32(whole), dr.zeros(mi.UInt32, N)
    unfinished, mixed = dr.full(mi.Bool, False, N), dr.zeros(mi.UInt32, N)
    blended = dr.zeros(mi.Float, N) if mixed_mass else None
    lit_length = dr.select(whole, w * (gamma_max - gamma_min), 0.0)
    resolved = 0
    if todo is None or dr.width(todo):
        take = (lambda v: v) if todo is None else (lambda v: dr.gather(type(v), v, todo))
        sb, sa, s0, s1 = (take(v) for v in (beta, alpha, gamma_min, gamma_max))
        dr.eval(sb, sa, s0, s1)
        walk = WALKERS[traversal](tree, rect, _picks(slices, sa, interpolate), sb, s0, s1,
                                  _zeros(C * r, dr.width(sb)), _accumulator(tables, sb), K)
        part = [walk.acc, walk.lit_runs, walk.iterations, ~walk.finished, walk.mixed,
                walk.lit_length]
        if mixed_mass:
            free = combine(frame, tables, sigma_s_I, sb, mixed_sums(
                walk, rect, _picks(slices, sa, True), s0, s1, _accumulator(tables, sb), C * r),
                beta_min)
            part.append(free[0] + free[1] + free[2])
        elif K:        # not the short rays: ``short_segments`` replaces their sums
            idx = dr.compress((walk.mixed > 0) & ~short_rays(rect, s0, s1))
            resolved = dr.width(idx)
            if resolved:
                sb_, sa_, s0_, s1_ = (dr.gather(mi.Float, v, idx) for v in (sb, sa, s0, s1))
                runs = [[dr.gather(mi.UInt32, v, idx) for v in vs]
                        for vs in (walk.run_start, walk.run_length)]
                delta = correct_edges(
                    rect, _picks(slices, sa_, True), *runs, sb_, s0_, s1_,
                    lambda g, act: own_light_ray(frame, scene, light, sb_, sa_, g, act),
                    _accumulator(tables, sb_), C * r)
                part[0] = tuple(a + d for a, d in zip(walk.acc, spread(delta, idx, dr.width(sb))))
        if todo is None:
            acc, intervals, iterations, unfinished, mixed, lit_length, *rest = part
            blended = rest[0] if rest else blended
        else:
            fields = (*acc, intervals, iterations, unfinished, mixed, lit_length) + (
                (blended,) if mixed_mass else ())
            for dst, src in zip(fields, (*part[0], *part[1:])):
                dr.scatter(dst, src, todo)
            dr.eval(fields)   # not dirty
    if scene is not None and rect is not None:      # segments too short for the leaves
        short = short_rays(rect, gamma_min, gamma_max)
        idx = dr.compress(short)
        if dr.width(idx):
            exact = short_segments(frame, tables, light, scene,
                                   *(dr.gather(mi.Float, v, idx) for v in
                                     (beta, alpha, gamma_min, gamma_max)))
            acc = tuple(dr.select(short, e, a) for a, e in zip(acc, spread(exact, idx, N)))
            dr.eval(acc)
    return Inscatter(combine(frame, tables, sigma_s_I, beta, acc, beta_min), intervals,
                     iterations, unfinished, mixed, resolved,
                     0 if todo is None else N - dr.width(todo), lit_length=lit_length, sums=acc,
                     mixed_mass=blended)


def combine(frame: Frame, tables: LowRankTables, sigma_s_I: np.ndarray, beta, sums,
            beta_min: float) -> mi.Color3f:
    """``L_in = max(0, sigma_s I h(beta) span(beta) sum_m A_m(beta) sums_m)`` per channel,
    ``sums`` the traversal's ``sum_intervals dG_m`` (flattened ``[channel, rank]``), ``span``
    the row's ``du / dv`` (``LowRankTables.span``: 1 unless the rows start at the rays'
    start)."""
    total = _table_sums(tables, beta, sums)
    if tables.channels == 1:
        total = total * 3
    k = mi.Color3f(*total) * (halo(frame, beta, beta_min) * tables.span(beta))
    return dr.maximum(k * vec3(sigma_s_I, mi.Color3f), 0.0)


def mass(tables: LowRankTables, beta, sums):
    """The in-scatter's scale of the tables' ``sums``: ``sum_channels sum_m A_m(beta)
    sums_m`` (the kernel's, without the light's and the halo's factors)."""
    return sum(_table_sums(tables, beta, sums))


def _table_sums(tables: LowRankTables, beta, sums) -> list:
    """Per channel ``sum_m A_m(beta) sums_m`` (``sums`` flattened ``[channel, rank]``)."""
    r, A, fb = tables.rank, _packed(tables, "A"), tables.beta_index(beta)
    return [sum(a * sums[c * r + q] for q, a in enumerate(_lerp(A, c, tables.ranks[c], fb)))
            for c in range(tables.channels)]
