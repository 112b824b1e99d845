"""Step 3: one 1D min-max tree per epipolar slice, and its traversal.

Implicit binary heap ("Ahnentafel" order) over the ``n`` gamma samples of a slice: node 1 is
the root, node k has children 2k and 2k+1, leaves are nodes n..2n-1. Node k at level
``l = floor(log2 k)`` covers leaves ``[(k - 2^l) n / 2^l, (k - 2^l + 1) n / 2^l)``. A view ray
with angle beta is lit in a node where ``min > beta``, shadowed where ``max <= beta``.
A light with a weight per light ray (spot falloff, texture) gets a second tree of the weights'
(min, max): a lit node is taken whole only where its weight is one value (``min == max``), so
that a weight edge (the end of a spot's beam, a gobo's pattern) is resolved to the leaf, as a
shadow edge is.
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from .rectify import Rectified
from .scene import opaque

WEIGHT_EDGE = 0.25   # two slices' weights this far apart (relative) disagree: a texture edge


@dataclass
class MinMaxTree:
    """``nodes`` flattened ``[slice, node, (min, max)]``, ``2 n`` nodes per slice (node 0 unused).

    Min and max of a node sit side by side so that traversal reads both with one packet gather.
    """
    nodes: mi.Float
    n_slices: int
    n_leaves: int
    weights: mi.Float | None = None   # the weights' tree, same layout (None: no weight)

    @property
    def levels(self) -> int:
        return self.n_leaves.bit_length() - 1

    @property
    def tmin(self) -> mi.Float:
        """Node minima, flattened ``[slice, node]``."""
        return dr.gather(mi.Float, self.nodes, 2 * dr.arange(mi.UInt32, dr.width(self.nodes) // 2))

    @property
    def tmax(self) -> mi.Float:
        """Node maxima, flattened ``[slice, node]``."""
        return dr.gather(mi.Float, self.nodes, 2 * dr.arange(mi.UInt32, dr.width(self.nodes) // 2) + 1)


def build_tree(rect: Rectified, leaves_only: bool = False) -> MinMaxTree:
    """Build all slices' trees (of B, and of the weights where there are) level by level by
    parallel min/max reduction; ``leaves_only``: write the leaf level only (all that ``scan``
    reads; the inner nodes stay unset)."""
    n, S = rect.n_gamma, rect.n_slices
    if n & (n - 1):
        raise ValueError(f"gamma samples must be a power of two, got {n}")
    weights = None if rect.weight is None else _levels(rect.weight, S, n, leaves_only)
    return MinMaxTree(_levels(rect.B, S, n, leaves_only), S, n, weights)


def _levels(values: mi.Float, S: int, n: int, leaves_only: bool) -> mi.Float:
    """Heap nodes ``[slice, node, (min, max)]`` of ``values`` (flattened ``[slice, leaf]``)."""
    lo = hi = values
    nodes = dr.empty(mi.Float, S * 2 * n * 2)     # every node but the unused node 0 is written
    count = n
    while count >= (n if leaves_only else 1):   # level of `count` nodes per slice, leaves up
        idx = dr.arange(mi.UInt32, S * count)
        if count < n:                 # reduce the level below: a fresh array, no in-place update
            pl = dr.gather(mi.Array2f, lo, idx)    # the two children: one packet
            ph = pl if hi is lo else dr.gather(mi.Array2f, hi, idx)
            lo, hi = dr.minimum(pl[0], pl[1]), dr.maximum(ph[0], ph[1])
        dr.scatter(nodes, mi.Array2f(lo, hi), (idx // count) * (2 * n) + count + idx % count)
        dr.eval(lo, hi)               # with the scatter: one kernel per level
        count //= 2
    dr.eval(nodes)
    return nodes


@dataclass
class Walk:
    """Result of ``traverse``, per view ray."""
    DRJIT_STRUCT = {"acc": tuple, "lit_runs": mi.UInt32, "iterations": mi.UInt32,
                    "finished": mi.Bool, "mixed": mi.UInt32, "mixed_runs": mi.UInt32,
                    "run_start": list, "run_length": list, "lit_length": mi.Float}
    acc: tuple               # what ``accumulate`` folded
    lit_runs: mi.UInt32      # maximal runs with light weight > 0
    iterations: mi.UInt32    # nodes visited
    finished: mi.Bool        # False: stopped by the iteration bound (corrupt tree)
    mixed: mi.UInt32         # leaves in taken nodes where the slices disagree (node-granular:
                             # a node straddling gamma_min or gamma_max counts whole)
    mixed_runs: mi.UInt32    # maximal runs of such leaves
    run_start: list          # first leaf of each of the first ``record_runs`` runs
    run_length: list         # their lengths in leaves
    lit_length: mi.Float     # Int w dgamma over [gamma_min, gamma_max] (radians)


def traverse(tree: MinMaxTree, rect: Rectified, slices, beta, gamma_min, gamma_max, acc,
             accumulate, record_runs: int = 0) -> Walk:
    """Walk the trees of one or two slices along view rays and fold the lit parts into ``acc``.

    ``slices`` is ``[(index, weight), ...]`` (one slice, or two blended linearly). Over
    ``[gamma_min, gamma_max]`` the ray's light weight ``w(gamma)`` (sum of the slices'
    ``weight * V``, times the spot falloff) is piecewise constant on tree nodes, so
    ``Int w f dgamma = sum_b (w_before(b) - w_after(b)) F(b)`` over the points b where w
    changes, F an antiderivative. ``accumulate(acc, gamma, coeff, active) -> acc`` must add
    ``coeff * F(gamma)``; it is called once per change of w (after the loop, or per visited
    node, masked: see ``_walk``) and once at the end.
    A node is taken whole when it is uniform (``min > beta``: lit, ``max <= beta``: shadowed)
    in every slice, else its children are visited; for a light whose weight has edges, a node
    of at most ``LEAF_SCAN`` leaves whose visibility is uniform and whose weight alone varies
    is walked leaf by leaf instead (a texture's smooth parts and a falloff ramp change w at
    every leaf: the same changes without visiting the inner nodes). Leaves of taken nodes
    where the slices disagree are counted, and the first ``record_runs`` maximal runs of them
    (consecutive leaves) are returned, so that a caller can correct them. Each node is visited
    at most once: the loop stops within ``2 n`` iterations even for corrupt trees.
    """
    def advance(k, beyond, descend):
        up = k >> dr.tzcnt(~k)                   # climb while k is a right child
        skip = dr.select(up == 0, 0, up + 1)
        return dr.select(beyond, 0, dr.select(descend, 2 * k, skip))
    return _walk(tree, rect, slices, beta, gamma_min, gamma_max, acc, accumulate, record_runs,
                 dr.full(mi.UInt32, 1, dr.width(beta)), advance, "minmax_traverse")


def scan(tree: MinMaxTree, rect: Rectified, slices, beta, gamma_min, gamma_max, acc,
         accumulate, record_runs: int = 0) -> Walk:
    """``traverse`` without the tree (the ablation): the leaves of the ray's slices (the
    rectified map; only the tree's leaf level is read) are scanned one by one from the leaf of
    ``gamma_min`` to that of ``gamma_max``. Same arguments, same ``Walk``; ``iterations`` is the
    number of leaves visited."""
    n = tree.n_leaves
    first = mi.UInt32(dr.clip(gamma_min / opaque(rect.dgamma), 0.0, n - 1.0))

    def advance(k, beyond, descend):
        return dr.select(beyond | (k + 1 == 2 * n), 0, k + 1)
    return _walk(tree, rect, slices, beta, gamma_min, gamma_max, acc, accumulate, record_runs,
                 mi.UInt32(n) + first, advance, "minmax_scan")


def record(records, slot, gamma, coeff, active):
    """Store ``(gamma, coeff)`` at ``slot`` of ``records`` (two Float arrays) where active:
    a change for ``fold_records`` (a scatter, no table read inside a loop)."""
    dr.scatter(records[0], gamma, slot, active)
    dr.scatter(records[1], coeff, slot, active)


def fold_records(acc, accumulate, records, base, count, label: str):
    """``accumulate(acc, gamma, coeff, True)`` over the ``count`` records of each ray, stored
    at ``base, base + 1, ...`` of ``records``, in order."""
    def body(t, acc):
        gamma, coeff = (dr.gather(mi.Float, v, base + t) for v in records)
        return t + 1, accumulate(acc, gamma, coeff, mi.Bool(True))
    start = dr.zeros(mi.UInt32, dr.width(count))
    return dr.while_loop((start, acc), lambda t, acc: t < count, body, label=label)[1]


LEAF_SCAN = 8   # weight-edge lights: nodes of at most this many leaves whose visibility is
                # uniform but whose weight varies are walked leaf by leaf (``traverse``)
CHANGE_SLOTS = 32          # changes of w recorded per ray during a walk, folded after it
CHANGE_RECORDS = 1 << 25   # records (8 bytes each) per walk at most: fewer slots for more rays


def _walk(tree, rect, slices, beta, gamma_min, gamma_max, acc, accumulate, record_runs, k0,
          advance, label) -> Walk:
    """The loop shared by ``traverse`` and ``scan``: from node ``k0``, classify node k, fold it
    when taken, go on to ``advance(k, beyond, descend)`` (0 ends the walk).

    The loop records each change of w (its gamma and ``w_before - w_after``) in a ray's slots,
    and ``accumulate`` folds them after it: the table reads then cost one lookup per change,
    not a masked one per visited node. Weighted lights (whose ramp or texture leaves change w
    at every leaf) and rays with more changes than slots (walked again) fold them in the loop."""
    n, dg, K = tree.n_leaves, opaque(rect.dgamma), record_runs
    bases = [(mi.UInt32(i) * (2 * n), mi.UInt32(i) * n, w) for i, w in slices]
    has_weight = tree.weights is not None
    leaf_scan = has_weight and rect.weight_edges and LEAF_SCAN > 1
    bound = 2 * n
    width = dr.width(beta)
    ray = dr.arange(mi.UInt32, width)
    zf = lambda: dr.zeros(mi.Float, width)     # noqa: E731  (distinct arrays: += is in place)
    zu = lambda: dr.zeros(mi.UInt32, width)    # noqa: E731

    def run(slots, g_max, acc):
        """The walk over ``[gamma_min, g_max]`` (its state), changes recorded in ``slots``
        per ray (0: folded into ``acc`` in the loop)."""
        at = [dr.empty(mi.Float, width * slots) for _ in range(2)] if slots else None

        def cond(k, w_prev, end, runs, it, mixed, n_mix, last, starts, lengths, lit_len, acc,
                 changes, scan_last):
            return (k != 0) & (it < bound)

        def body(k, w_prev, end, runs, it, mixed, n_mix, last, starts, lengths, lit_len, acc,
                 changes, scan_last):
            level = 31 - mi.UInt32(dr.lzcnt(k))
            span = mi.UInt32(n) >> level
            lo = (k - (mi.UInt32(1) << level)) * span
            glo = dr.maximum(mi.Float(lo) * dg, gamma_min)
            ghi = dr.minimum(mi.Float(lo + span) * dg, g_max)
            beyond = glo >= g_max
            before = ghi <= gamma_min                # wholly in front of the near clip
            leaf = span == 1
            uniform, all_lit, all_dark = mi.Bool(True), mi.Bool(True), mi.Bool(True)
            w, first, differ, seen = mi.Float(0.0), None, mi.Bool(False), mi.Bool(True)
            for base, row, weight in bases:
                bmin, bmax = dr.gather(mi.Array2f, tree.nodes, base + k)
                lit = bmin > beta
                dark = bmax <= beta
                if has_weight:                       # lit and one weight, or dark
                    wmin, wmax = dr.gather(mi.Array2f, tree.weights, base + k, ~dark)
                    lw = dr.select(lit, wmin, 0.0)
                    w += weight * lw
                    lit &= wmin == wmax
                    if first is None:
                        first = lw
                    elif rect.weight_edges:          # lit in both, weights apart: an edge
                        differ |= dr.abs(lw - first) > WEIGHT_EDGE * dr.maximum(lw, first)
                else:
                    w += dr.select(lit, weight, 0.0)
                seen &= (bmin > beta) | dark         # visibility uniform, weights may vary
                uniform &= lit | dark
                all_lit &= lit
                all_dark &= dark
            live = ~beyond & ~before
            take = live & (uniform | leaf)
            lit_len += dr.select(take, w * (ghi - glo), 0.0)
            if len(bases) > 1:                       # one slice never disagrees with itself
                mix = take & (~(all_lit | all_dark) | differ)
                mixed += dr.select(mix, span, 0)
                fresh = mix & (lo != last)           # not continuing the previous mixed node
                for q in range(K):
                    starts[q] = dr.select(fresh & (n_mix == q), lo, starts[q])
                    lengths[q] = dr.select(mix & (n_mix - mi.UInt32(~fresh) == q),
                                           lengths[q] + span, lengths[q])
                n_mix += mi.UInt32(fresh)
                last = dr.select(mix, lo + span, dr.select(take, mi.UInt32(0xFFFFFFFF), last))
            change = take & (w != w_prev)
            if slots:
                record(at, ray * slots + changes, glo, w_prev - w, change & (changes < slots))
            else:
                acc = accumulate(acc, glo, w_prev - w, change)
            changes += mi.UInt32(change)
            runs += mi.UInt32(change & (w_prev == 0))
            w_prev = dr.select(take, w, w_prev)
            end = dr.select(take, ghi, end)
            nxt = advance(k, beyond, live & ~take)
            if leaf_scan:                # a small node whose weight alone varies: leaf by leaf
                start = live & ~take & seen & (span <= LEAF_SCAN)
                nxt = dr.select(beyond, 0, dr.select(start, k * span, dr.select(
                    leaf & (k < scan_last), k + 1, nxt)))
                scan_last = dr.select(start, (k + 1) * span - 1, scan_last)
            return (nxt, w_prev, end, runs, it + 1, mixed, n_mix, last, starts, lengths,
                    lit_len, acc, changes, scan_last)

        state = (mi.UInt32(k0), zf(), zf(), zu(), zu(), zu(), zu(),
                 dr.full(mi.UInt32, 0xFFFFFFFF, width), [zu() for _ in range(K)],
                 [zu() for _ in range(K)], zf(), acc, zu(), zu())
        out = dr.while_loop(state, cond, body, label=label)
        dr.eval(out, at)
        return out, at

    slots = 0 if has_weight else min(CHANGE_SLOTS, CHANGE_RECORDS // max(width, 1))
    (k, w_prev, end, runs, it, mixed, n_mix, _, starts, lengths, lit_len, folded,
     changes, _), at = run(slots, gamma_max, acc)
    if slots:
        count = dr.minimum(changes, slots)
        folded = fold_records(acc, accumulate, at, ray * slots, count, label + "_fold")
        over = changes > slots
        if dr.any(over)[0]:                      # again, folding in the loop (the others: empty)
            again = run(0, dr.select(over, gamma_max, gamma_min), acc)[0][11]
            folded = tuple(dr.select(over, a, f) for a, f in zip(again, folded))
    if rect.open_end:            # beyond the map every light ray misses every shape: w = 1
        top = mi.Float(n) * dg
        tail = gamma_max > top
        start = dr.maximum(gamma_min, top)
        joined = end == start                    # the walk ended at the map's end
        folded = accumulate(folded, start, dr.select(joined, w_prev, 0.0) - 1.0, tail)
        lit_len += dr.select(tail, gamma_max - start, 0.0)
        end = dr.select(tail, gamma_max, end)
        w_prev = dr.select(tail, 1.0, w_prev)
    acc = accumulate(folded, end, w_prev, w_prev != 0)
    walk = Walk(acc, runs, it, k == 0, mixed, n_mix, starts, lengths, lit_len)
    dr.eval(walk)                # one launch: the loop would otherwise rerun for each output
    return walk


def corrupt_slices(rect: Rectified, tree: MinMaxTree | None) -> mi.Bool:
    """Per slice: True where the rectified map or the tree holds what no valid input gives.

    Rectified: ``B`` NaN, finite outside ``[0, pi]``, or ``-inf`` where no weight is 0.
    Trees (``build_tree``'s invariants, for B and the weights): a node that is not the
    (min, max) of its two children, or a leaf that is not its sample -- NaN, ``min > max``
    and values changed after the build all break one of these.
    """
    n = rect.n_gamma
    B = rect.B
    bad = dr.isnan(B) | (dr.isfinite(B) & ((B < 0) | (B > dr.pi)))
    bad |= (B == -dr.inf) & (True if rect.weight is None else rect.weight > 0)
    flag = dr.block_reduce(dr.ReduceOp.Max, mi.UInt32(bad), n)    # per slice (a row each)
    if tree is not None:
        flag = dr.maximum(flag, _broken(tree.nodes, B, rect.n_slices, n))
        if tree.weights is not None:
            flag = dr.maximum(flag, _broken(tree.weights, rect.weight, rect.n_slices, n))
    return flag > 0


def _broken(nodes: mi.Float, values: mi.Float, S: int, n: int) -> mi.UInt32:
    """Per slice: 1 where a node of ``nodes`` is not the (min, max) of its children, or a leaf
    not its value of ``values``."""
    idx = dr.arange(mi.UInt32, S * 2 * n)
    s, k = idx // (2 * n), idx % (2 * n)
    leaf = k >= n
    lo, hi = dr.gather(mi.Array2f, nodes, idx)
    c0 = dr.gather(mi.Array2f, nodes, s * (2 * n) + 2 * k, ~leaf & (k > 0))
    c1 = dr.gather(mi.Array2f, nodes, s * (2 * n) + 2 * k + 1, ~leaf & (k > 0))
    b = dr.gather(mi.Float, values, s * n + k - n, leaf)
    want_lo = dr.select(leaf, b, dr.minimum(c0[0], c1[0]))
    want_hi = dr.select(leaf, b, dr.maximum(c0[1], c1[1]))
    wrong = (k > 0) & ~((lo == want_lo) & (hi == want_hi))
    return dr.block_reduce(dr.ReduceOp.Max, mi.UInt32(wrong), 2 * n)
