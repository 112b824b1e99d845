"""The validated envelope: conditions under which a render may be outside the accuracy the
project promises (README: in-scatter relMSE <= 2e-4 at the default settings), each naming its
figure in ``Result.warnings`` next to the passes' own ("phase peak", "sun path", "corrupt
stage data", "near-clip overflow"). ``light_pass`` records each pass's ``table_check`` (one
line) and ``visibility check``, ``pipeline.render`` warns of the image's ``table_error``,
``visibility_error`` and ``lit_error``.

Table error. The low-rank tables stand for the visibility-free kernel integral of each ray,
``L_u = sigma_s I Int_t0^t1 w rho(theta) / r^2 exp(-sigma_t (t - t0 + r)) dt`` (w the
light's weight of the light ray through the point, 1 for a point light; the near-clip factor
``exp(sigma_t (t0 - offset))`` included, as the image has it; ``offset`` where the rows start
at ``lowrank.Start``). On ``SAMPLE_RAYS`` camera rays spread over the image the render's closed
form, ``sigma_s I h(beta) sum_m A_m(beta) sum_pieces w (G_m(u_b) - G_m(u_a))`` read from the
float32 tables as the radiance stage reads them (``radiance.combine``), is compared with
``L_u`` by a float64 Gauss-Legendre quadrature in t (``unshadowed``: panels graded
geometrically around the point nearest the light; on the device, ``unshadowed_launch``; a
weighted light: ``weighted_values``).
The figure (``table_relmse``) is the floored relMSE ``mean((ours - L_u)^2 / (L_u^2 + eps
S^2))`` of the passes summed, i.e. of the image's in-scatter, S the 99th percentile of
``L_u`` (at least ``table_tolerance`` x that of the weighted lights' unweighted kernel,
``TableCheck.floor``, as the stress suite floors it), eps = ``RELMSE_EPS`` (the validation's
metric). It measures every error of the tables alike: the rank, the grid against the phase
peak, a kernel that underflows float32 or loses its digits in ``G(u_b) - G(u_a)`` where the
medium in front of the rays' start is thick (the factor ``exp(sigma_t t0)`` amplifies the
tables' error relative to the bright part of their row), a light's cone or texture that
lights only a dim stretch of the rows in dense fog (the tables' error relative to what is lit
is then far above their error over the whole row). It does not see visibility (the
occluders). Rays within ``CORE`` of a light (where the halo is clamped,
``light_pass.halo_floor``) or of its antipode are left out, as the validation leaves them out.
Lights without tables (the sun, a camera at the light) are not in the figure.

Visibility error. On each pass's own rays (``visibility_rays``: EDGE_RAYS near its light's
image or antipode, as many along its shadows' edges where the slices are blended, as many in
the azimuths of shapes that lie between slices, and CHECK_RAYS spread over the rest, each
weighed by the image rays it stands for) the pass's
in-scatter, as the render made it (its map's leaves, slices, chords, epipolar samples), is
compared with the same kernel over the rays' own traced light rays
(``visibility_sums``: the segment in parts of equal unshadowed in-scatter, each part's edge
found by tracing; the point lights' tables, the sun's closed form). The image's floored
relMSE so estimated (``visibility_relmse``, the passes summed, each divided as the relMSE
divides: by the image's in-scatter with the pass's own term replaced by the reference)
above TABLE_RELMSE warns "visibility error" (``visibility_error``): shadows that the slices
or the rectified samples do not resolve, a shadow map's texels, a texture's or a fog volume's
edges that the map's leaves blur (a light whose weight has edges: its weight's steps are
placed as a shadow's edges are). It does not see the tables' error (the same kernel on both
sides), nor a shadow or a texel narrower than a part that lies inside one.

The tables under the shadows. On the same rays and lit parts the exact kernel is integrated
too (``visibility_sums``' ``density``: the point lights' ``light_pass.lit_density``, the
sun's closed form as it is), and the image's figure against it (``visibility_relmse(...,
"exact")``) above TABLE_RELMSE warns "table error" where neither check has (``lit_error``):
the tables' error where the light reaches, which the unshadowed table check reads against
the unshadowed in-scatter, far brighter than a shadowed image.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import drjit as dr
import mitsuba as mi
import numpy as np

from .minmax import fold_records
from .scene import opaque

TABLE_RELMSE = 2e-4     # the README's in-scatter promise: a larger figure warns
PASS_RELMSE = 1.0       # a pass's own figure above this (its tables' error above its own
                        # in-scatter: they do not stand for its light, and the sampled rays do
                        # not bound the others) warns, however small its part of the image
RELMSE_EPS = 1e-2       # the floor of the relMSE (validation.metrics.RELMSE_EPS)
FLOAT32_TINY = float(np.finfo(np.float32).tiny)
SAMPLE_RAYS = 256       # rays the tables' check takes (``checked_rays``)
CHECK_RAYS = 128        # rays the visibility check spreads over the image (``visibility_rays``)
SCALE_RAYS = 4096       # ... and those its scale, the image's P99, is read on (forward_fog at
                        # 256 samples: 0.68 on 128 rays, 0.33 on all, visibility_relmse)
HALO_PIXELS = 32.0      # ... and those within this many pixels of the light's image or its
EDGE_RAYS = 64          # antipode (this many of them), where errors gather in the brightest
                        # pixels, and as many along the shadows' edges (``visibility_rays``)
CORE = 1e-5             # rays within this angle (rad) of the light or its antipode: not checked
PANELS = 4.0 ** np.arange(-3, 26)   # panel ends tc +- b 4^k around the nearest point
NODES = np.polynomial.legendre.leggauss(8)
WEIGHT_CUTS = 16        # weighted lights: each checked ray cut in this many parts of gamma
CHECK_PARTS = 128       # visibility_sums: equal parts of each checked ray's segment
CHECK_SUBPARTS = 32     # ... a part whose ends differ: traced at this many sub-parts' ends
WEIGHT_STEP = 1e-2      # ... a light whose weight has edges: a part whose ends' weights
                        # differ by more than this share of the larger holds an edge;
LIT_NODES = np.polynomial.legendre.leggauss(4)   # visibility_sums' quadrature of a side
EDGE_PARTS = 256        # its parts (a slide's texels: projector_slide's figure at the
                        # defaults 1.1e-4 in 128 parts, 2.4e-5 in 256, real 7.9e-6)


def floored_relmse(ours: np.ndarray, ref: np.ndarray, floor: float = 0.0) -> float:
    """``mean((ours - ref)^2 / (ref^2 + eps S^2))``, S the larger of ``floor`` and the P99 of
    |ref| (else its maximum); 0 where S is below float32's normal range (the image is 0 there,
    whatever the tables); a non-finite ``ours`` counts as infinite, a non-finite ``ref`` (a
    ray through the light) not at all."""
    known = np.isfinite(ref)
    ours, ref = ours[known], ref[known]
    S = float(np.percentile(np.abs(ref), 99) or np.abs(ref).max()) if ref.size else 0.0
    S = max(S, floor)
    if S < FLOAT32_TINY:
        return 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        q = ((ours - ref) / S) ** 2 / ((ref / S) ** 2 + RELMSE_EPS)
    return float(np.mean(np.where(np.isfinite(q), q, np.inf)))


def _panels(C, L, w, t0, t1, cuts=None):
    """(o, ends) of ``unshadowed``'s quadrature: the rays' origins ``C + t0 w`` (n x 3) and
    their panel ends (n x E, sorted, in ``[0, t_max]``, ``t_max = min(t1 - t0, 1e30)``): 0,
    t_max, the point nearest the light ``tc``, ``tc +- b 4^k`` (b its distance to the light;
    ``PANELS``) and ``cuts`` (n x P distances from the origin), if given."""
    o = C + t0[:, None] * w
    t_max = np.minimum(t1 - t0, 1e30)
    tc = np.clip(np.einsum("ij,ij->i", L - o, w), 0.0, t_max)
    b = np.maximum(np.linalg.norm(L - (o + tc[:, None] * w), axis=1), 1e-12)
    # panels wider than every ray's segment fall on its ends (zero width): left out
    panels = PANELS[PANELS < 4.0 * np.max(t_max / b)]
    ends = np.concatenate([np.zeros((len(w), 1)), t_max[:, None], tc[:, None],
                           tc[:, None] - b[:, None] * panels,
                           tc[:, None] + b[:, None] * panels]
                          + ([] if cuts is None else [cuts]), axis=1)
    return o, np.sort(np.clip(ends, 0.0, t_max[:, None]), axis=1)


def _panel_integrals(o, L, w, ends, sigma_s_I, sigma_t, g: float) -> np.ndarray:
    """``L_u`` over each panel ``[ends_k, ends_k+1]`` of the rays from ``o`` along ``w``
    (3 x n x (E - 1), float64): 8-point Gauss-Legendre in t, the light at distance
    ``r = sqrt(b^2 + (p - t)^2)`` and ``cos(theta) = (p - t) / r`` from the node at t (p the
    ray's point nearest the light, b its distance to it)."""
    from .lowrank import phase_hg
    p = np.einsum("ij,ij->i", L - o, w)[:, None, None]
    b2 = np.sum((L - o - p[:, :, 0] * w) ** 2, axis=1)[:, None, None]
    lo, hi = ends[:, :-1, None], ends[:, 1:, None]
    x, wts = NODES
    t = 0.5 * (hi - lo) * x + 0.5 * (hi + lo)                       # (rays, panels, nodes)
    r = np.maximum(np.sqrt(b2 + (p - t) ** 2), 1e-300)
    # a node on the light (a ray through it) is inf, as the in-scatter there
    with np.errstate(under="ignore", over="ignore", divide="ignore", invalid="ignore"):
        f = phase_hg((p - t) / r, g) / r ** 2 * 0.5 * (hi - lo) * wts
        path = t + r
        sums = {st: np.sum(f * np.exp(-st * path), axis=2) for st in set(sigma_t)}
    return np.array([s * sums[st] for s, st in zip(sigma_s_I, sigma_t)])


def unshadowed(C, L, w, t0, t1, sigma_s_I, sigma_t, g: float) -> np.ndarray:
    """``L_u`` of the module docstring (3 x n, float64) for rays from ``C`` along ``w`` (n x 3)
    over ``[t0, t1]`` (t1 may be inf), a point light at ``L``: 8-point Gauss-Legendre on
    panels ``[0, t1 - t0]`` cut at the point nearest the light, ``tc``, and at
    ``tc +- b 4^k`` (b its distance to the light; ``PANELS``)."""
    o, ends = _panels(C, L, w, t0, t1)
    return _panel_integrals(o, L, w, ends, sigma_s_I, sigma_t, g).sum(axis=2)


class TableCheck(NamedTuple):
    """One pass's tables against the quadrature on the checked camera rays
    (``checked_rays``): ``ours`` and ``ref`` (3 x N, float64, 0 on a ray without a segment in
    the medium), ``core`` (N: within CORE of the pass's light or its antipode, where the
    figure leaves the ray out), ``floor`` (3 x N: ``Weights.tolerance`` x the in-scatter
    the tables approximate, unweighted at the light's largest weight; 0 for a light of
    weight 1, whose ``ref`` is that in-scatter)."""
    ours: np.ndarray
    ref: np.ndarray
    core: np.ndarray
    floor: np.ndarray


class Weights(NamedTuple):
    """A pass whose light weighs its light rays (a spot's falloff, a texture, a light shining
    into a fog volume): its rectified map (``rect.weight``), slices, the slice angle of every
    camera ray, linear slice interpolation or not, and ``Settings.table_tolerance`` (the
    tables' nominal error relative to the unweighted kernel: ``TableCheck.floor``; 0 for a
    light shining into a fog volume, whose map's weights hold ``exp(sigma_t r_in)`` too: their
    largest times the unweighted kernel would overstate the in-scatter it stands for)."""
    rect: object
    slices: object
    alpha: object
    interpolate: bool
    tolerance: float


def _upload(x, cls=mi.Float):
    """numpy ``x`` as an evaluated Dr.Jit array in Dr.Jit's own memory, for a kernel that
    reads it per lane: an array made from numpy memory is read in place, and whether that
    memory is 64-byte aligned (by chance) is part of the kernel, so each case compiled its
    own (~25 ms); only this copy comes in both kinds (two small kernels, compiled once)."""
    v = cls(np.ascontiguousarray(x).ravel()) + opaque(0, cls)
    dr.eval(v)
    return v


def _gamma(beta, t, D: float) -> np.ndarray:
    """numpy float64 twin of ``epipolar.gamma_at`` (finite t)."""
    return np.arctan2(t * np.sin(beta), (D - t) + 2.0 * t * np.sin(0.5 * beta) ** 2)


def checked_rays(n: int, count: int = SAMPLE_RAYS) -> mi.UInt32:
    """``checked_indices`` as Dr.Jit indices."""
    return mi.UInt32(checked_indices(n, count))


@functools.lru_cache(maxsize=64)
def checked_indices(n: int, count: int = SAMPLE_RAYS) -> np.ndarray:
    """``count`` of ``n`` camera rays (all, if fewer), ascending: ray ``floor(n frac(1/2 +
    j / phi))`` for j = 0, 1, ..., phi the golden ratio, spread over the image's rows and
    columns alike (every k-th ray, with k a multiple of the image's width, would check one
    column). Numpy uint32, read-only, made once per ``n, count`` (every frame asks again)."""
    if n <= count:
        idx = np.arange(n, dtype=np.uint32)
    else:
        j = np.arange(count)
        idx = np.unique((n * ((0.5 + j * (math.sqrt(5.0) - 1.0) / 2.0) % 1.0))
                        .astype(np.uint32))
    idx.flags.writeable = False
    return idx


def pass_checks(parts: dict, kind: str) -> list:
    """The checks of one light's passes (``parts[...<kind>]``, "table check" or "visibility
    check": one pass's, or ``"<r|g|b>/<kind>"`` for a coloured texture's), those made."""
    return [c for k, c in parts.items() if k.endswith(kind) and c is not None]


def light_checks(lights: list) -> list:
    """The ``TableCheck``s of the image's lights, ``lights`` = [(parts, inscatter)]: each
    light's passes' (``parts[...table check]``); for a light without tables (the sun, a
    camera at the light, exact tables) its in-scatter on the checked rays (``inscatter``:
    Dr.Jit, per camera ray, as the image has it) as both ``ours`` and ``ref``: no error of the
    tables, but part of the image's scale. None of the lights has tables: [] (the figure is
    0, nothing is read)."""
    found = [pass_checks(parts, "table check") for parts, _ in lights]
    if not any(found):
        return []
    checks = []
    for own, (_, inscatter) in zip(found, lights):
        if not own:
            v = np.asarray(dr.gather(mi.Color3f, inscatter, checked_rays(dr.width(inscatter))),
                           np.float64).reshape(3, -1)
            own = [TableCheck(v, v, np.zeros(v.shape[1], bool), np.zeros_like(v))]
        checks += own
    return checks


class VisibilityCheck(NamedTuple):
    """One pass's in-scatter on its checked camera rays (``visibility_rays``): ``idx`` (N),
    ``weight`` (N: the image's rays each stands for), ``ours`` (as rendered), ``ref`` (the
    same kernel over the rays' own traced light rays, ``visibility_sums``), ``floor`` (the
    unshadowed in-scatter's share that floors the scale) and ``exact`` (the exact kernel
    over the same lit parts: ``visibility_sums``' ``density``; ``ref`` where the kernel is
    exact); 3 x N each, float64, as the image has them."""
    idx: np.ndarray
    weight: np.ndarray
    ours: np.ndarray
    ref: np.ndarray
    floor: np.ndarray
    exact: np.ndarray


def visibility_rays(beta, pixel_angle: float, mixed=None, hidden=None) -> tuple:
    """(rays, weights) of a pass's visibility check, in strata: EDGE_RAYS of the camera rays
    within HALO_PIXELS pixels of the light's image or its antipode (``min(beta, pi - beta)``)
    outside its CORE, and the halo's share of CHECK_RAYS besides (a small image may lie
    within it whole), spread as ``checked_rays`` spreads, each standing for count / their
    number; EDGE_RAYS of the others whose walk met leaves where the two blended slices
    disagree, drawn with probability in proportion to ``mixed`` (per ray, > 0 there: the
    unshadowed in-scatter of those leaves, ``radiance.mixed_sums``, which bounds what the blend
    may get wrong; None: no such stratum, as where those leaves are resolved by tracing) by
    systematic sampling along its cumulative sum (a ray drawn k times is taken once, k times
    weighed), each standing for ``sum(mixed) / (EDGE_RAYS mixed)`` rays, so that the figure
    is unbiased; EDGE_RAYS of the others where ``hidden`` (per ray: in the alpha arc of a
    shape between two slices, ``epipolar.hidden_arcs``, whose shadow the map lacks; None:
    none), spread alike, each standing for count / their number; and CHECK_RAYS
    ``checked_rays`` spread over the image without those, standing for the rest alike. An
    error confined to the halo, the brightest pixels, the rays that run along a shadow's edge
    or the shadow of a shape between slices falls between spread rays (blended slices on
    sun_behind: 98 % of the error on 100 of the 65536 rays)."""
    n = dr.width(beta)
    side = dr.minimum(beta, dr.pi - beta)
    near = (side < HALO_PIXELS * pixel_angle) & (side > CORE)
    rays, weights = [], []

    def spread_over(members: np.ndarray, k: int):
        """A stratum: ``k`` of ``members`` spread as ``checked_indices`` spreads, each
        standing for its share of them."""
        picked = members[checked_indices(len(members), k)]
        rays.append(picked)
        weights.append(np.full(len(picked), len(members) / max(len(picked), 1)))
    halo = np.asarray(dr.compress(near), np.uint32)            # its size: the count
    count = len(halo)
    share = int(round(CHECK_RAYS * count / max(n, 1)))      # the spread rays' share of it too
    spread_over(halo, EDGE_RAYS + share)
    taken = near
    if mixed is not None:
        m = np.where(np.asarray(near, bool), 0, np.asarray(mixed, np.float64))
        total = m.sum()
        if total > 0:
            drawn = np.searchsorted(np.cumsum(m), total * (np.arange(EDGE_RAYS) + 0.5) / EDGE_RAYS,
                                    side="right")
            picked, times = np.unique(drawn, return_counts=True)
            rays.append(picked.astype(np.uint32))
            weights.append(times * total / (EDGE_RAYS * m[picked]))
            taken = near | (mixed > 0)
            count += int(np.count_nonzero(m))
    if hidden is not None:
        inside = np.asarray(dr.compress(hidden & ~taken), np.uint32)
        if len(inside):
            spread_over(inside, EDGE_RAYS)
            taken, count = taken | hidden, count + len(inside)
    spread = checked_indices(n, CHECK_RAYS)
    spread = spread[~np.asarray(dr.gather(mi.Bool, taken, mi.UInt32(spread)), bool)]
    rays.append(spread)
    weights.append(np.full(len(spread), (n - count) / max(len(spread), 1)))
    return mi.UInt32(np.concatenate(rays)), np.concatenate(weights)


def _weighted_p99(values: np.ndarray, weight: np.ndarray) -> float:
    """The 99th percentile of ``values`` (3 x N) with each ray counted ``weight`` times (a
    halo ray once, a spread one for the image's rays it stands for)."""
    v = values.ravel()
    w = np.broadcast_to(weight, values.shape).ravel()
    order = np.argsort(v)
    cum = np.cumsum(w[order])
    return float(v[order][min(np.searchsorted(cum, 0.99 * cum[-1]), len(v) - 1)])


def visibility_relmse(checks, inscatter, against: str = "ref") -> float:
    """The image's visibility figure: per pass, the sum over its checked rays of their
    weights (the image's rays each stands for) times ``((ours - ref) / S)^2 / ((R / S)^2 +
    eps)``, divided by the image's rays, summed over the passes. R is the reference the
    metric divides by: the image's in-scatter there (all lights: ``inscatter``, Dr.Jit per
    camera ray) with the pass's own term replaced by ``ref``, so that a ray the render lights
    and the reference leaves dark counts as much as in the validation's relMSE (with the
    image itself in R's place, such a ray counted at most 1). S is the P99 of the image on
    SCALE_RAYS ``checked_rays``, at least that of each pass's ``floor``; 0 where S is below
    float32's normal range; a non-finite difference counts as infinite, a ray with a
    non-finite ``ref`` as exact. ``against``: the ``VisibilityCheck`` field in ref's place."""
    return visibility_figures(checks, inscatter, (against,))[0]


def visibility_figures(checks, inscatter, against=("ref", "exact")) -> list:
    """``visibility_relmse`` against each field of ``against``, the image read once."""
    if not checks:
        return [0.0] * len(against)
    idx = [checked_indices(dr.width(inscatter), SCALE_RAYS)] + [c.idx for c in checks]
    values = np.asarray(dr.gather(mi.Color3f, inscatter, mi.UInt32(np.concatenate(idx))),
                        np.float64).reshape(3, -1)          # one gather, one read
    spread, *images = np.split(values, np.cumsum([i.size for i in idx[:-1]]), axis=1)
    S = max([float(np.percentile(np.abs(spread), 99) or np.abs(spread).max())] +
            [_weighted_p99(c.floor, c.weight) for c in checks if c.floor.size])
    if S < FLOAT32_TINY:
        return [0.0] * len(against)
    totals = []
    for name in against:
        total = 0.0
        for c, image in zip(checks, images):
            ref = getattr(c, name)
            with np.errstate(over="ignore", invalid="ignore"):
                q = ((c.ours - ref) / S) ** 2 / (((image - c.ours + ref) / S) ** 2 + RELMSE_EPS)
            q = np.where(np.isfinite(ref), np.where(np.isfinite(q), q, np.inf), 0.0)
            total += float(np.sum(q.mean(axis=0) * c.weight)) / dr.width(inscatter)
        totals.append(total)
    return totals


def visibility_sums(beta, lo, hi, visible, accumulator, mass, sums: int, edges: bool = False,
                    density=None):
    """Per checked ray (``beta``, its map coordinate segment ``[lo, hi]``: gamma of a point
    light, ``s = t sin(beta)`` of the sun), the ``sums``-tuple ``Int v dF`` of its own light
    rays' weight ``v = [lit] w`` (``visible(ray, x, active) -> (lit, w)``, traced; ``F`` of
    ``accumulator(ray) -> accumulate``, ``acc += coeff F(x)``; both take the lanes' ray
    indices). The segment is cut in CHECK_PARTS (EDGE_PARTS with ``edges``) parts of equal
    unshadowed in-scatter (``mass(ray, sums)``: the in-scatter's scale of ``sums``,
    increasing along the ray; its inverse read from a table of it at as many equal steps of
    the segment, linear between them: any partition is exact, this one only spreads the
    parts), traced at their ends; a part whose ends
    differ in ``lit`` is traced at the ends of CHECK_SUBPARTS sub-parts and its edge placed
    in the middle of the first that changes. With ``edges`` (the light's weight has edges: a
    texture, a fog volume's silhouette) a part whose ends' weights differ by more than
    WEIGHT_STEP of the larger is an edge too, placed where the weight first leaves the
    nearer half of that difference. Each side of the edge takes its end's ``lit`` and the
    weight at its middle (``visible`` with ``active`` False: the weight of a light ray not
    traced). A shadow narrower than a part, lying inside it, is missed, and so is a second
    edge inside a part."""
    M = EDGE_PARTS if edges else CHECK_PARTS
    n = dr.width(beta)
    point = dr.arange(mi.UInt32, n * (M + 1))              # the parts' ends, traced once
    ray, j = point // (M + 1), point % (M + 1)
    base = ray * (M + 1)
    x0, x1 = (dr.gather(mi.Float, v, ray) for v in (lo, hi))
    accumulate = accumulator(ray)
    zero = tuple(dr.zeros(mi.Float, dr.width(point)) for _ in range(sums))
    step = (x1 - x0) * (1.0 / M)
    table = mass(ray, accumulate(zero, dr.select(j == M, x1, dr.fma(mi.Float(j), step, x0)),
                                 1.0, True))                # F at M + 1 equal steps
    dr.eval(table)
    f0, f1 = (dr.gather(mi.Float, table, base + k) for k in (0, M))
    goal = f0 + mi.Float(j) * (1.0 / M) * (f1 - f0)
    k = mi.UInt32(0)                   # the last step whose F is at most the goal: halving
    for half in (M >> (i + 1) for i in range(M.bit_length() - 1)):
        k = dr.select(dr.gather(mi.Float, table, base + k + half) <= goal, k + half, k)
    fa, fb = (dr.gather(mi.Float, table, base + k + d) for d in (0, 1))
    u = dr.select(fb > fa, dr.clip((goal - fa) / dr.select(fb > fa, fb - fa, 1.0), 0.0, 1.0), 0.0)
    x = dr.select(j == 0, x0, dr.select(j == M, x1, dr.fma(mi.Float(k) + u, step, x0)))
    lit, v = visible(ray, x, x1 > x0)
    v = v if edges else dr.zeros(mi.Float, dr.width(point))   # a weight without edges: unread
    dr.eval(x, lit, v)
    lane = dr.arange(mi.UInt32, n * M)
    ray, end = lane // M, lane + lane // M                  # ``point`` of the part's first end
    active = dr.gather(mi.Float, hi, ray) > dr.gather(mi.Float, lo, ray)
    xa, xb = dr.gather(mi.Float, x, end), dr.gather(mi.Float, x, end + 1)
    la, lb = dr.gather(mi.Bool, lit, end), dr.gather(mi.Bool, lit, end + 1)
    wa, wb = dr.gather(mi.Float, v, end), dr.gather(mi.Float, v, end + 1)
    step = (dr.abs(wb - wa) > WEIGHT_STEP * dr.maximum(wa, wb)) if edges else mi.Bool(False)
    edge = active & ((la != lb) | step)
    e = mi.Float(xb)                        # where the part's first end's state ends
    width = xb - xa
    dr.eval(e, xa, width, la, lb, wa, wb, step, edge)   # one kernel: the gathers read them
    at = dr.compress(edge)                  # the parts whose ends differ: their edge
    if dr.width(at):
        S = CHECK_SUBPARTS
        sub = dr.arange(mi.UInt32, dr.width(at) * (S - 1))
        part, i = dr.gather(mi.UInt32, at, sub // (S - 1)), sub % (S - 1) + 1
        ls, vs = visible(part // M, dr.gather(mi.Float, xa, part) + mi.Float(i) * (1.0 / S)
                         * dr.gather(mi.Float, width, part), True)
        dr.eval(ls, vs)
        p, d = (dr.gather(mi.Float, u, at) for u in (xa, width))
        l0, w0, w1, jump = (dr.gather(type(u), u, part) for u in (la, wa, wb, step))
        differs = ls != l0                  # per sub-point i of its part
        if edges:
            differs |= jump & (dr.abs(vs - w0) > 0.5 * dr.abs(w1 - w0))
        first = dr.block_reduce(dr.ReduceOp.Min, dr.select(differs, mi.Float(i) - 0.5, S - 0.5),
                                S - 1)      # the first sub-point that differs from the start
        dr.scatter(e, p + first * (1.0 / S) * d, at)
    no = mi.Bool(False)                     # the weights at the sides' middles, untraced
    va = dr.select(la, visible(ray, 0.5 * (xa + e), no)[1], 0.0)
    vb = dr.select(lb, visible(ray, 0.5 * (e + xb), no)[1], 0.0)
    accumulate = accumulator(ray)
    acc = tuple(dr.zeros(mi.Float, dr.width(lane)) for _ in range(sums))
    acc = accumulate(accumulate(accumulate(acc, xa, -va, active), e, va - vb, active), xb, vb,
                     active)
    dr.eval(acc)                            # one kernel, then the block sums
    out = tuple(dr.block_sum(c, M) for c in acc)
    if density is None:
        return out
    dr.eval(e, xa, xb, la, lb, active)
    return out, _lit_quadrature(n, M, e, xa, xb, la, lb, active, density)


def _lit_quadrature(n: int, M: int, e, xa, xb, la, lb, active, density) -> list:
    """Per ray and channel (Float64), ``Int density`` over the lit sides of its parts
    (``visibility_sums``: ``[xa, e]`` lit where ``la``, ``[e, xb]`` where ``lb``) by
    Gauss-Legendre at LIT_NODES nodes a side; ``density(ray, x, active) -> [3 Float64]``."""
    Q = len(LIT_NODES[0])
    lane = dr.arange(mi.UInt32, n * M * 2 * Q)
    part, second, node = lane // (2 * Q), (lane // Q) % 2 == 1, lane % Q
    lo = mi.Float64(dr.select(second, dr.gather(mi.Float, e, part), dr.gather(mi.Float, xa, part)))
    hi = mi.Float64(dr.select(second, dr.gather(mi.Float, xb, part), dr.gather(mi.Float, e, part)))
    lit = dr.select(second, dr.gather(mi.Bool, lb, part), dr.gather(mi.Bool, la, part)) \
        & dr.gather(mi.Bool, active, part) & (hi > lo)
    table = _constants()
    x = 0.5 * (hi - lo) * dr.gather(mi.Float64, table["lit_x"], node) + 0.5 * (hi + lo)
    half = 0.5 * (hi - lo) * dr.gather(mi.Float64, table["lit_w"], node)
    f = density(part // M, x, lit)
    values = [dr.select(lit, v * half, 0.0) for v in f]
    dr.eval(values)
    return [dr.block_sum(v, M * 2 * Q) for v in values]


def lit_error(checks, fig: float, warnings: dict) -> dict:
    """``{"table error": message}`` when ``fig`` (``visibility_relmse`` of the passes'
    ``VisibilityCheck``s against their ``exact``: the exact kernel over the rays' own lit
    parts) exceeds ``TABLE_RELMSE`` and neither "table error" nor "visibility error" is in
    ``warnings`` already (the tables' error where the light reaches, which the unshadowed
    check can read as small against the unshadowed in-scatter of a shadowed image), else {}."""
    if fig <= TABLE_RELMSE or {"table error", "visibility error"} & set(warnings):
        return {}
    n = sum(len(c.idx) for c in checks)
    return {"table error": (
        f"on {n} sampled rays the in-scatter has a relMSE of {fig:.2g} against the exact "
        f"kernel over the rays' own lit parts, above {TABLE_RELMSE:g}: the tables' error "
        "where the light reaches (a thick medium, a dark image; a higher rank lowers it)")}


def visibility_error(checks, fig: float) -> dict:
    """``{"visibility error": message}`` when ``fig`` (``visibility_relmse`` of the passes'
    ``VisibilityCheck``s) exceeds ``TABLE_RELMSE`` (the promise), else {}."""
    if fig <= TABLE_RELMSE:
        return {}
    n = sum(len(c.idx) for c in checks)
    return {"visibility error": (
        f"on {n} sampled rays the in-scatter has a relMSE of {fig:.2g} against the same "
        f"kernel over the rays' own traced light rays, above {TABLE_RELMSE:g}: the shadows "
        "are not resolved (narrower than the slices' spacing or the rectified samples, a "
        "shadow map's texels; smaller slice_spacing, more gamma_samples, "
        "rectification='trace' lower it)")}


def unshadowed_launch(C, L, w, t0, t1, sigma_s_I, sigma_t, g: float) -> list:
    """``unshadowed`` as one Dr.Jit Float64 launch (and one block sum), per channel a Float64
    per ray, for rays from ``C`` (3, numpy) along ``w`` (Vector3f) over ``[t0, t1]`` (Float; t1
    may be inf). Lanes are (ray, panel, node); the ends need no sort, their order is known:
    0, ``tc - b 4^k`` (k descending), ``tc``, ``tc + b 4^k``, ``t_max``, each clipped to
    ``[0, t_max]`` (the panels ``unshadowed`` leaves out have zero width here). The frame's
    values and the medium's are opaque (a new camera reuses the kernel)."""
    from .lowrank import phase_hg
    F, K, N = mi.Float64, len(PANELS), len(NODES[0])
    P = 2 * K + 2                                       # panels per ray
    i = dr.arange(mi.UInt32, dr.width(t0) * P * N)
    ray, j, node = i // (P * N), (i // N) % P, i % N
    C, L = ([opaque(v, F) for v in np.asarray(x, np.float64)] for x in (C, L))
    w = [F(dr.gather(mi.Float, w[k], ray)) for k in range(3)]
    start, end = (F(dr.gather(mi.Float, v, ray)) for v in (t0, t1))
    o = [c + start * d for c, d in zip(C, w)]
    t_max = dr.minimum(end - start, 1e30)
    p = sum((l - a) * d for l, a, d in zip(L, o, w))
    tc = dr.clip(p, 0.0, t_max)
    b = dr.maximum(dr.sqrt(sum(dr.square(l - a - tc * d) for l, a, d in zip(L, o, w))), 1e-12)
    b2 = sum(dr.square(l - a - p * d) for l, a, d in zip(L, o, w))
    table = _constants()

    def at(e):                                          # the e-th end, e in [0, P]
        s = mi.Int32(e) - (K + 1)
        k = mi.UInt32(dr.clip(dr.abs(s) - 1, 0, K - 1))
        x = tc + dr.select(s < 0, -b, b) * dr.gather(F, table["panels"], k)
        x = dr.select(s == 0, tc, dr.select(e == 0, 0.0, dr.select(e == P, t_max, x)))
        return dr.clip(x, 0.0, t_max)
    lo, hi = at(j), at(j + 1)
    t = 0.5 * (hi - lo) * dr.gather(F, table["x"], node) + 0.5 * (hi + lo)
    r = dr.maximum(dr.sqrt(b2 + dr.square(p - t)), 1e-300)
    f = phase_hg((p - t) / r, g) / (r * r) * 0.5 * (hi - lo) * dr.gather(F, table["w"], node)
    sums = {st: dr.block_sum(f * dr.exp(-opaque(st, F) * (t + r)), P * N)
            for st in set(np.asarray(sigma_t, np.float64).tolist())}
    return [opaque(s, F) * sums[st] for s, st in zip(np.asarray(sigma_s_I, np.float64).tolist(),
                                                      np.asarray(sigma_t, np.float64).tolist())]


_CONSTANTS: dict = {}


def _constants() -> dict:
    """``PANELS`` and the Gauss-Legendre ``NODES`` and ``LIT_NODES`` as Float64 Dr.Jit arrays
    (made once)."""
    if not _CONSTANTS:
        _CONSTANTS.update({k: _upload(v, mi.Float64) for k, v in
                           (("panels", PANELS), ("x", NODES[0]), ("w", NODES[1]),
                            ("lit_x", LIT_NODES[0]), ("lit_w", LIT_NODES[1]))})
    return _CONSTANTS


def read_check(ours, ref, inner) -> TableCheck:
    """A ``TableCheck`` of per-channel Dr.Jit ``ours`` and ``ref`` (floor 0), read in one
    evaluation; ``inner``: the rays outside a light's core."""
    dr.eval(ours, ref, inner)
    n = dr.width(ours[0])
    return TableCheck(*(np.array([np.asarray(v, np.float64) for v in vs]) for vs in
                        (ours, ref)), ~np.asarray(inner, bool), np.zeros((3, n)))


def read_visibility(idx, weight, ours, ref, floor, exact=None) -> VisibilityCheck:
    """A ``VisibilityCheck`` of per-channel Dr.Jit ``ours``, ``ref``, ``floor``, ``exact``
    (None: ``ref``), read in one evaluation."""
    dr.eval(ours, ref, floor, () if exact is None else exact)
    read = lambda vs: np.array([np.asarray(v, np.float64) for v in vs])   # noqa: E731
    ours, ref, floor = map(read, (ours, ref, floor))
    return VisibilityCheck(np.asarray(idx, np.uint32), weight, ours, ref, floor,
                           ref if exact is None else read(exact))


def at_image(color, sigma_t, span) -> list:
    """Per channel, ``color`` (a pass's in-scatter) times ``exp(sigma_t span)`` in Float64:
    the near-clip factor of ``pipeline._near_clip`` (``span`` = the fog's start minus the
    pass's ``offset``), as the image has it."""
    return [mi.Float64(color[c]) * dr.exp(opaque(float(sigma_t[c]), mi.Float64) * span)
            for c in range(3)]


def table_check(frame, tables, sigma_s_I, w, beta, gamma_min, gamma_max, beta_min, sigma_t,
                g: float, t0, t1, offset=0.0, weights=None) -> TableCheck | None:
    """The tables of a pass against ``L_u`` over the checked camera rays (``checked_rays``):
    directions ``w``, ``beta``, ``[gamma_min, gamma_max]``, camera distances ``[t0, t1]`` in
    the medium (Dr.Jit), for a pass with ``tables`` and
    ``sigma_s_I``, ``sigma_t`` (RGB), HG ``g``, whose tables count the view attenuation from
    ``offset`` (``LightPass.offset``: 0, or per ray where their rows start at
    ``lowrank.Start``), so the image's factor is ``exp(sigma_t (t0 - offset))``. A light whose
    weight is 1: ``sigma_s I h(beta) sum_m A_m(beta) (G_m(u_b) - G_m(u_a))`` against
    ``unshadowed_launch``, all on the device and read back once. A light that weighs its
    light rays (``weights``, ``Weights``): ``weighted_values``. None where the tables are
    exact (a closed form)."""
    from .radiance import _accumulator, _picks, _zeros, combine
    n = dr.width(beta)
    if n == 0 or tables.exact:
        return None
    idx = checked_rays(n)
    b, g0, g1, s0, s1 = (dr.gather(mi.Float, v, idx) for v in
                         (beta, gamma_min, gamma_max, t0, t1))
    off = dr.gather(mi.Float, offset, idx) if isinstance(offset, mi.Float) else mi.Float(offset)
    inner = (b > CORE) & (b < dr.pi - CORE)
    seen = (g1 > g0) & inner
    sig = np.broadcast_to(np.asarray(sigma_t, np.float64), 3)
    s_I = np.broadcast_to(np.asarray(sigma_s_I, np.float64), 3)
    acc = _accumulator(tables, b)
    sums = _zeros(tables.channels * tables.rank, dr.width(idx))
    dirs = dr.gather(mi.Vector3f, w, idx)
    if weights is None:
        sums = acc(acc(sums, g1, 1.0, seen), g0, -1.0, seen)
        ours = combine(frame, tables, s_I, b, sums, beta_min)
        ref = unshadowed_launch(frame.C, frame.L, dirs, s0, s1, s_I, sig, g)
        ours, ref = ([dr.select(seen, v, 0.0) for v in vs] for vs in (
            at_image(ours, sig, mi.Float64(s0) - mi.Float64(off)), ref))
        return read_check(ours, ref, inner)
    dr.eval(b, g0, g1, s0, s1, off, inner, seen)
    keep, core = np.asarray(seen, bool), ~np.asarray(inner, bool)
    out = TableCheck(*np.zeros((2, 3, len(keep))), core, np.zeros((3, len(keep))))
    if not keep.any():
        return out
    bk, ga, gb, start, end = (np.asarray(v, np.float64)[keep] for v in (b, g0, g1, s0, s1))
    picks = _picks(weights.slices, dr.gather(mi.Float, weights.alpha, idx), weights.interpolate)
    peak = dr.max(weights.rect.weight)
    dr.eval(picks, peak, dirs)
    picks = [tuple(np.broadcast_to(np.asarray(v, t), keep.shape)[keep]   # nearest: f = 1
                   for v, t in ((i, np.int64), (f, np.float64))) for i, f in picks]
    gamma, coeff, ref, free = weighted_values(
        frame, weights.rect, picks, s_I, sig, g,
        np.asarray(dirs, np.float64).reshape(3, -1).T[keep], bk, ga, gb, start, end)
    out.floor[:, keep] = weights.tolerance * float(peak[0]) * free
    E = coeff.shape[1]
    records = np.zeros((2, len(keep), E))     # the rays not seen: coefficients 0
    records[:, keep] = gamma, coeff
    sums = fold_records(sums, acc, tuple(mi.Float(v.ravel()) for v in records),
                        dr.arange(mi.UInt32, len(keep)) * opaque(E, mi.UInt32),
                        opaque(E, mi.UInt32), "table_check")
    ours = np.asarray(combine(frame, tables, s_I, b, sums, beta_min), np.float64).reshape(3, -1)
    with np.errstate(over="ignore", invalid="ignore"):
        out.ours[:, keep] = ours[:, keep] * np.exp(
            sig[:, None] * (start - np.broadcast_to(np.asarray(off, np.float64), keep.shape)[keep]))
    out.ref[:, keep] = ref
    return out


def weighted_values(frame, rect, picks, sigma_s_I, sigma_t, g: float, w, beta, gamma_min,
                    gamma_max, t0, t1) -> tuple:
    """(gamma, coeff, ref, free) of ``table_check`` for a light that weighs its light rays, on
    rays ``w`` (n x 3) at ``beta`` from ``t0`` to ``t1`` (numpy), ``picks`` their slices and
    blend weights (``radiance._picks``, numpy): the weight selects a part of each row (a cone
    that lights only a dim stretch of the rays in dense fog), where the tables' error relative
    to what is lit can be far above their error over the whole row. Each ray's panels
    (``_panels``, cut also at WEIGHT_CUTS - 1 angles evenly in gamma) take the weight ``w_k``
    of the rectified map's leaf at their middle (``rect.weight``), blended between the ray's
    slices as the radiance stage blends them; the tables' ``sum_k w_k (G(u_k+1) - G(u_k))`` is
    ``sum_e coeff_e G(gamma_e)`` over the ends (n x E: ``coeff_e = w_e-1 - w_e``, ``w_-1 = w_E
    = 0``), against ``ref = sum_k w_k L_u,k`` (``_panel_integrals``); ``free = sum_k
    L_u,k``, the unweighted kernel's."""
    gam = gamma_min[:, None] + (gamma_max - gamma_min)[:, None] * (
        np.arange(1, WEIGHT_CUTS) / WEIGHT_CUTS)
    with np.errstate(divide="ignore"):       # t(gamma) = D sin(gamma) / sin(beta + gamma)
        cuts = frame.D * np.sin(gam) / np.sin(beta[:, None] + gam) - t0[:, None]
    o, ends = _panels(frame.C, frame.L, w, t0, t1, np.nan_to_num(cuts, posinf=1e30))
    n, E = ends.shape
    with np.errstate(invalid="ignore"):
        gamma = _gamma(beta[:, None], t0[:, None] + ends, frame.D)
        mid = _gamma(beta[:, None], t0[:, None] + 0.5 * (ends[:, :-1] + ends[:, 1:]), frame.D)
    gamma[:, 0], gamma[:, -1] = gamma_min, gamma_max     # the ray's own, as the radiance stage
    leaf = np.clip(np.nan_to_num(mid / rect.dgamma, nan=rect.n_gamma), 0,
                   rect.n_gamma - 1).astype(np.int64)     # NaN: a sky ray's far panel
    wk = sum(f[:, None] * np.asarray(dr.gather(mi.Float, rect.weight, _upload(
        i[:, None] * rect.n_gamma + leaf, mi.UInt32)), np.float64).reshape(n, E - 1)
        for i, f in picks)
    parts = _panel_integrals(o, frame.L, w, ends, sigma_s_I, sigma_t, g)
    return (gamma, -np.diff(np.pad(wk, ((0, 0), (1, 1))), axis=1), np.sum(parts * wk, axis=2),
            np.sum(parts, axis=2))


def table_relmse(checks) -> float:
    """The table-error figure of the module docstring: the floored relMSE of the passes'
    ``TableCheck``s summed (the image's lights and channels; the rays in any pass's core left
    out), its scale S at least the P99 of their ``floor``s summed."""
    if not checks:
        return 0.0
    keep = ~np.any([c.core for c in checks], axis=0)
    ours, ref, floor = (sum(getattr(c, k) for c in checks)[:, keep] for k in ("ours", "ref",
                                                                             "floor"))
    return floored_relmse(ours, ref, float(np.percentile(floor, 99)) if floor.size else 0.0)


def table_error(checks) -> dict:
    """``{"table error": message}`` when ``table_relmse(checks)``, the image's figure,
    exceeds ``TABLE_RELMSE``, or one pass's own figure (``table_relmse([check])``) exceeds
    ``PASS_RELMSE``; else {}."""
    fig = table_relmse(checks)
    own = max((table_relmse([c]) for c in checks), default=0.0) if len(checks) > 1 else fig
    if fig <= TABLE_RELMSE and own <= PASS_RELMSE:
        return {}
    said = [f"the tables' unshadowed in-scatter has a relMSE of {fig:.2g} against a quadrature "
            f"of the kernel on sampled rays" + (f", above {TABLE_RELMSE:g}" if fig > TABLE_RELMSE
                                                 else "")]
    if own > PASS_RELMSE:
        said.append(f"one light's alone has {own:.2g} against its own in-scatter, above "
                    f"{PASS_RELMSE:g} (its tables do not stand for it, and between the sampled "
                    "rays it may be far off)")
    return {"table error": "; ".join(said) + (
        ": the image may be wrong (a thick medium in front of where the rays start amplifies "
        "the tables' error, and so does a light's cone or texture that lights only a dim part "
        "of the rays; a higher rank or kernel_grid lowers it)")}
