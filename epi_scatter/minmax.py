"""Step 3: one 1D min-max tree per epipolar slice, and its traversal.

Implicit binary heap ("Ahnentafel" order) over the ``n`` gamma samples of a slice: node 1 is
the root, node k has children 2k and 2k+1, leaves are nodes n..2n-1. Node k at level
``l = floor(log2 k)`` covers leaves ``[(k - 2^l) n / 2^l, (k - 2^l + 1) n / 2^l)``. A view ray
with angle beta is lit in a node where ``min > beta``, shadowed where ``max <= beta``.
Spot leaves whose weight lies strictly between 0 and 1 are stored as (-inf, +inf) so that
traversal always reaches them and can apply their weight.
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from .rectify import Rectified


@dataclass
class MinMaxTree:
    """``tmin``/``tmax`` flattened ``[slice, node]`` with ``2 n`` nodes per slice (node 0 unused)."""
    tmin: mi.Float
    tmax: mi.Float
    n_slices: int
    n_leaves: int

    @property
    def levels(self) -> int:
        return self.n_leaves.bit_length() - 1


def build_tree(rect: Rectified) -> MinMaxTree:
    """Build all slices' trees level by level by parallel min/max reduction."""
    n, S = rect.n_gamma, rect.n_slices
    if n & (n - 1):
        raise ValueError(f"gamma samples must be a power of two, got {n}")
    lo, hi = rect.B, rect.B
    if rect.weight is not None:
        ramp = (rect.weight > 0) & (rect.weight < 1)
        lo, hi = dr.select(ramp, -dr.inf, lo), dr.select(ramp, dr.inf, hi)
    tmin = dr.zeros(mi.Float, S * 2 * n)
    tmax = dr.zeros(mi.Float, S * 2 * n)
    count = n
    while count >= 1:                 # level of `count` nodes per slice, from the leaves up
        if count < n:                 # reduce the level below: a fresh array, no in-place update
            idx = dr.arange(mi.UInt32, S * count)
            lo = dr.minimum(dr.gather(mi.Float, lo, 2 * idx), dr.gather(mi.Float, lo, 2 * idx + 1))
            hi = dr.maximum(dr.gather(mi.Float, hi, 2 * idx), dr.gather(mi.Float, hi, 2 * idx + 1))
            dr.eval(lo, hi)
        idx = dr.arange(mi.UInt32, S * count)
        dst = (idx // count) * (2 * n) + count + idx % count
        dr.scatter(tmin, lo, dst)
        dr.scatter(tmax, hi, dst)
        count //= 2
    dr.eval(tmin, tmax)
    return MinMaxTree(tmin, tmax, S, n)


def traverse(tree: MinMaxTree, rect: Rectified, slice_idx, beta, gamma_min, gamma_max, acc,
             accumulate):
    """Find the lit gamma intervals in ``[gamma_min, gamma_max]`` of view rays, fold them into ``acc``.

    ``accumulate(acc, ga, gb, weight, active) -> acc`` is called for each maximal lit run
    (weight 1) and for each weighted spot leaf, with ``gamma_min <= ga < gb <= gamma_max``.
    Each node is visited at most once, so the loop is bounded by ``2 n`` iterations even for
    corrupt trees. Returns ``(acc, intervals, iterations, finished)``.
    """
    n, dg = tree.n_leaves, rect.dgamma
    base = mi.UInt32(slice_idx) * (2 * n)
    row = mi.UInt32(slice_idx) * n
    has_weight = rect.weight is not None
    bound = 2 * n

    def cond(k, is_open, start, end, count, it, acc):
        return (k != 0) & (it < bound)

    def body(k, is_open, start, end, count, it, acc):
        level = 31 - mi.UInt32(dr.lzcnt(k))
        span = mi.UInt32(n) >> level
        lo = (k - (mi.UInt32(1) << level)) * span
        glo = dr.maximum(mi.Float(lo) * dg, gamma_min)
        ghi = dr.minimum(mi.Float(lo + span) * dg, gamma_max)
        beyond = glo >= gamma_max
        before = ghi <= gamma_min                # wholly in front of the near clip: skip
        leaf = span == 1
        bmin = dr.gather(mi.Float, tree.tmin, base + k)
        bmax = dr.gather(mi.Float, tree.tmax, base + k)
        b = dr.gather(mi.Float, rect.B, row + lo, leaf)
        w = dr.gather(mi.Float, rect.weight, row + lo, leaf) if has_weight else mi.Float(1.0)
        lit = ~beyond & ~before & dr.select(leaf, b > beta, bmin > beta)
        shadow = ~beyond & ~lit & (leaf | (bmax <= beta))
        descend = ~beyond & ~lit & ~shadow & ~before
        plain = lit & (~leaf | (w >= 1))
        weighted = lit & ~plain
        close = is_open & ~plain & ~descend
        acc = accumulate(acc, start, end, mi.Float(1.0), close)
        acc = accumulate(acc, glo, ghi, w, weighted)
        count += mi.UInt32(close) + mi.UInt32(weighted)
        start = dr.select(plain & ~is_open, glo, start)
        end = dr.select(plain, ghi, end)
        is_open = plain | (is_open & descend)
        up = k >> dr.tzcnt(~k)                   # climb while k is a right child
        skip = dr.select(up == 0, 0, up + 1)
        k = dr.select(beyond, 0, dr.select(descend, 2 * k, skip))
        return k, is_open, start, end, count, it + 1, acc

    zero = dr.zeros(mi.Float, dr.width(beta))
    state = (dr.full(mi.UInt32, 1, dr.width(beta)), dr.zeros(mi.Bool, dr.width(beta)), zero,
             zero, dr.zeros(mi.UInt32, dr.width(beta)), dr.zeros(mi.UInt32, dr.width(beta)), acc)
    k, is_open, start, end, count, it, acc = dr.while_loop(state, cond, body,
                                                          label="minmax_traverse")
    acc = accumulate(acc, start, end, mi.Float(1.0), is_open)
    return acc, count + mi.UInt32(is_open), it, k == 0
