"""epi_scatter.minmax: node min/max against a numpy per-node reduction, and the traversal's lit
intervals against a brute-force numpy scan of the leaves (lit iff B > beta), on random trees."""
import math
from dataclasses import replace

import epi_scatter  # noqa: F401  (selects LLVM before drjit/mitsuba)
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from conftest import to_np
from epi_scatter.minmax import MinMaxTree, build_tree, corrupt_slices, scan, traverse
from epi_scatter.rectify import Rectified


def random_B(rng, S, n, p_inf=0.15):
    """Piecewise-constant random rows (runs of leaves, as occluders give), with +-inf."""
    B = np.empty((S, n))
    for s in range(S):
        j = 0
        while j < n:
            run = int(rng.integers(1, max(2, n // 6)))
            u = rng.uniform()
            val = np.inf if u < p_inf else (-np.inf if u < p_inf + 0.03 else rng.uniform(0, 1.6))
            B[s, j:j + run] = val
            j += run
    return B


def make_rect(B, weight=None, gamma_range=math.pi):
    S, n = B.shape
    w = None if weight is None else mi.Float(weight.ravel().astype(np.float32))
    return Rectified(mi.Float(B.ravel().astype(np.float32)), w, S, n, gamma_range / n)


def brute_tree(leaves_lo, leaves_hi):
    """numpy: (S, 2n) min / max of every heap node (node 0 unused, left at 0)."""
    S, n = leaves_lo.shape
    tmin, tmax = np.zeros((S, 2 * n)), np.zeros((S, 2 * n))
    for k in range(1, 2 * n):
        level = k.bit_length() - 1
        span = n >> level
        lo = (k - (1 << level)) * span
        tmin[:, k] = leaves_lo[:, lo:lo + span].min(axis=1)
        tmax[:, k] = leaves_hi[:, lo:lo + span].max(axis=1)
    return tmin, tmax


# f(gamma) and antiderivatives F of the probe integrands: Int w f dgamma for each
PROBES = [(lambda g: np.ones_like(g), lambda g: g, lambda g: g),
          (lambda g: 2 * g, lambda g: g * g, lambda g: g * g),
          (lambda g: 3 * np.cos(3 * g), lambda g: np.sin(3 * g), lambda g: dr.sin(3 * g))]


def brute_traverse(B, W, dg, picks, beta, gmin, gmax, resolve=None):
    """numpy scan of the leaves: per lane, Int w F' over [gmin, gmax] for each probe, and the
    number of lit runs (w turning non-zero), with the light weight of leaf j
    ``w_j = sum over picked slices of weight * (B[s, j] > beta) * W[s, j]``; with ``resolve``
    (numpy f(gamma)), a leaf where the picked slices disagree takes f(leaf centre) instead.
    Also returns whether any leaf in the window had disagreeing slices.
    """
    n = B.shape[1]
    ints = np.zeros((len(PROBES), beta.size))
    runs = np.zeros(beta.size, int)
    w_prev = np.zeros(beta.size)
    mixed = np.zeros(beta.size, bool)
    for j in range(n):
        lo, hi = np.maximum(j * dg, gmin), np.minimum((j + 1) * dg, gmax)
        inside = hi > lo
        w = np.zeros(beta.size)
        lits = []
        for sl, weight in picks:
            lw = np.ones(beta.size) if W is None else W[sl, j]
            lits.append(B[sl, j] > beta)
            w += weight * np.where(lits[-1], lw, 0.0)
        disagree = inside & np.any([lt != lits[0] for lt in lits], axis=0)
        mixed |= disagree
        if resolve is not None:
            w = np.where(disagree, resolve(np.full(beta.size, (j + 0.5) * dg)), w)
        w = np.where(inside, w, 0.0)
        for p, (_, F, _) in enumerate(PROBES):
            ints[p] += np.where(inside, w * (F(hi) - F(lo)), 0.0)
        runs += inside & (w != 0) & (w_prev == 0)
        w_prev = np.where(inside, w, w_prev)
    return ints, runs, mixed


def run_traverse(tree, rect, picks, beta, gmin, gmax, resolve=None, walker=traverse):
    """traverse() (or ``walker``, e.g. scan()) with an accumulator of the probes' F, checking that every point it is given
    lies in [gamma_min, gamma_max]."""
    g0, g1 = mi.Float(gmin.astype(np.float32)), mi.Float(gmax.astype(np.float32))
    eps = 1e-6

    def accumulate(acc, gamma, coeff, active):
        *vals, bad = acc
        out = [dr.select(active, v + coeff * F(gamma), v) for v, (_, _, F) in zip(vals, PROBES)]
        return (*out, bad | (active & ((gamma < g0 - eps) | (gamma > g1 + eps))))

    width = beta.size
    acc0 = tuple(dr.zeros(mi.Float, width) for _ in PROBES) + (dr.zeros(mi.Bool, width),)
    dpicks = [(mi.UInt32(np.asarray(sl).astype(np.uint32)), mi.Float(np.float32(1.0) * w))
              for sl, w in picks]
    extra = {} if resolve is None else {"resolve": resolve}
    walk = walker(tree, rect, dpicks, mi.Float(beta.astype(np.float32)), g0, g1, acc0,
                  accumulate, **extra)
    if hasattr(walk, "acc"):                                  # a Walk record
        acc, runs, it, done = walk.acc, walk.lit_runs, walk.iterations, walk.finished
        run_traverse.mixed = to_np(walk.mixed).astype(bool) if hasattr(walk, "mixed") else None
        run_traverse.lit_length = to_np(walk.lit_length)
    else:                                                     # (acc, lit_runs, iterations, finished)
        acc, runs, it, done = walk
        run_traverse.mixed = run_traverse.lit_length = None
    *vals, bad = acc
    return (np.stack([to_np(v) for v in vals]), to_np(runs).astype(int),
            to_np(bad).astype(bool), to_np(it).astype(int), to_np(done).astype(bool))


def check_against_brute_force(tree, rect, B, W, picks, beta, gmin, gmax, n, resolve=None,
                              walker=traverse):
    """``resolve``: (Dr.Jit, numpy) versions of a weight f(gamma), or None."""
    ints, runs, bad, it, done = run_traverse(tree, rect, picks, beta, gmin, gmax,
                                             None if resolve is None else resolve[0], walker)
    f32 = lambda x: np.asarray(x, np.float32).astype(np.float64)  # noqa: E731
    ref, ref_runs, mixed = brute_traverse(
        f32(B), None if W is None else f32(W), np.float32(rect.dgamma),
        [(sl, f32(w)) for sl, w in picks], f32(beta), f32(gmin), f32(gmax),
        None if resolve is None else resolve[1])
    assert not bad.any(), "a breakpoint outside [gamma_min, gamma_max]"
    np.testing.assert_allclose(ints, ref, atol=1e-4)
    assert np.array_equal(runs, ref_runs)
    assert done.all() and it.max() <= 2 * n
    if run_traverse.mixed is not None:
        assert np.array_equal(run_traverse.mixed, mixed)
    if run_traverse.lit_length is not None and resolve is None:   # probe 0 (f = 1): Int w
        np.testing.assert_allclose(run_traverse.lit_length, ref[0], atol=1e-4)
    return ref, ref_runs, it


def random_lanes(rng, S, n_lanes, gamma_range):
    sl = rng.integers(0, S, n_lanes)
    beta = rng.uniform(0, 1.7, n_lanes)
    gmin = rng.uniform(0, 0.3, n_lanes) * gamma_range * (rng.uniform(size=n_lanes) < 0.7)
    gmax = rng.uniform(0, 1.1, n_lanes) * gamma_range
    gmax[:50] = gamma_range                                   # the whole row
    return sl, beta, gmin, gmax


# ------------------------------------------------------------------------------------------
# build_tree
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [2, 32, 256, 1024])
def test_build_tree_vs_numpy_reduction(rng, n):
    S = 5
    B = random_B(rng, S, n)
    B.flat[rng.integers(0, B.size, 3)] = -np.inf
    tree = build_tree(make_rect(B))
    assert (tree.n_slices, tree.n_leaves, tree.levels) == (S, n, int(math.log2(n)))
    tmin, tmax = brute_tree(B.astype(np.float32), B.astype(np.float32))
    got_min = to_np(tree.tmin).reshape(S, 2 * n)
    got_max = to_np(tree.tmax).reshape(S, 2 * n)
    assert np.array_equal(got_min[:, 1:], tmin[:, 1:])
    assert np.array_equal(got_max[:, 1:], tmax[:, 1:])


def test_build_tree_of_weights(rng):
    """A weighted light: the tree of B as without weights, and the weights' (min, max) tree."""
    S, n = 3, 64
    B = random_B(rng, S, n)
    W = rng.choice([0.0, 0.4, 1.0, 2.5], size=(S, n), p=[0.2, 0.2, 0.4, 0.2])
    B = np.where(W == 0, -np.inf, B)
    tree = build_tree(make_rect(B, W))
    for nodes, values in ((tree.nodes, B), (tree.weights, W)):
        tmin, tmax = brute_tree(values.astype(np.float32), values.astype(np.float32))
        got = to_np(nodes).reshape(S, 2 * n, 2)
        assert np.array_equal(got[:, 1:, 0], tmin[:, 1:])
        assert np.array_equal(got[:, 1:, 1], tmax[:, 1:])
    assert build_tree(make_rect(B)).weights is None


def test_build_tree_rejects_non_power_of_two():
    with pytest.raises(ValueError, match="power of two"):
        build_tree(make_rect(np.zeros((2, 48))))


# ------------------------------------------------------------------------------------------
# traverse
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [8, 64, 256])
def test_traverse_one_slice_vs_brute_force_scan(rng, n):
    S, lanes, gr = 6, 3000, 2.9
    B = random_B(rng, S, n)
    rect = make_rect(B, gamma_range=gr)
    tree = build_tree(rect)
    sl, beta, gmin, gmax = random_lanes(rng, S, lanes, gr)
    ref, runs, it = check_against_brute_force(tree, rect, B, None, [(sl, np.ones(lanes))], beta,
                                              gmin, gmax, n)
    assert runs.max() >= 3 and (runs == 0).any()           # the data exercise both ends
    if n >= 64:
        assert it.mean() < n                                 # the tree prunes


@pytest.mark.parametrize("n", [16, 128])
def test_traverse_two_blended_slices_vs_brute_force_scan(rng, n):
    S, lanes, gr = 6, 3000, 2.9
    B = random_B(rng, S, n)
    rect = make_rect(B, gamma_range=gr)
    tree = build_tree(rect)
    sl, beta, gmin, gmax = random_lanes(rng, S, lanes, gr)
    f = rng.uniform(size=lanes)
    f[:100] = 0.0                                            # exactly on a slice
    picks = [(sl, 1.0 - f), ((sl + 1) % S, f)]
    check_against_brute_force(tree, rect, B, None, picks, beta, gmin, gmax, n)


def test_traverse_recorded_changes_fold_as_in_the_loop(rng, monkeypatch):
    """The changes of w recorded per ray and folded after the walk (``CHANGE_SLOTS``), with
    the rays that overflow their slots walked again: the sums of folding in the loop (0
    slots), bitwise, and the brute force."""
    from epi_scatter import minmax
    S, lanes, gr, n = 6, 3000, 2.9, 128
    B = random_B(rng, S, n)
    rect = make_rect(B, gamma_range=gr)
    tree = build_tree(rect)
    sl, beta, gmin, gmax = random_lanes(rng, S, lanes, gr)
    got = {}
    for slots in (0, 2, 32):
        monkeypatch.setattr(minmax, "CHANGE_SLOTS", slots)
        check_against_brute_force(tree, rect, B, None, [(sl, np.ones(lanes))], beta, gmin, gmax, n)
        got[slots] = run_traverse(tree, rect, [(sl, np.ones(lanes))], beta, gmin, gmax)[0]
    runs = run_traverse(tree, rect, [(sl, np.ones(lanes))], beta, gmin, gmax)[1]
    assert (runs > 1).mean() > 0.2 and (runs <= 1).mean() > 0.2   # both sides of 2 slots
    assert np.array_equal(got[0], got[2]) and np.array_equal(got[0], got[32])


@pytest.mark.parametrize("n", [16, 128])
def test_traverse_records_disagreeing_leaves_vs_brute_force(rng, n):
    """With ``record_runs=K`` the walk lists, as runs of consecutive leaves, every leaf in
    [gamma_min, gamma_max] where the two blended slices disagree (while at most K runs are
    needed), and counts them; runs are node-granular, so a node that straddles gamma_min or
    gamma_max may add leaves outside the segment (which correct_edges skips)."""
    S, lanes, gr, K = 6, 2000, 2.9, 3
    B = random_B(rng, S, n)
    rect = make_rect(B, gamma_range=gr)
    tree = build_tree(rect)
    sl, beta, gmin, gmax = random_lanes(rng, S, lanes, gr)
    f = rng.uniform(size=lanes)
    picks = [(sl, 1.0 - f), ((sl + 1) % S, f)]
    dpicks = [(mi.UInt32(np.asarray(s).astype(np.uint32)), mi.Float(np.float32(1.0) * w))
              for s, w in picks]
    acc0 = (dr.zeros(mi.Float, lanes),)
    walk = traverse(tree, rect, dpicks, mi.Float(beta.astype(np.float32)),
                    mi.Float(gmin.astype(np.float32)), mi.Float(gmax.astype(np.float32)), acc0,
                    lambda acc, g, c, active: (dr.select(active, acc[0] + c * g, acc[0]),), K)
    B32, b32 = B.astype(np.float32), beta.astype(np.float32)
    dg = np.float32(rect.dgamma)
    j = np.arange(n)
    inside = (np.minimum((j[None] + 1) * dg, gmax.astype(np.float32)[:, None])
              > np.maximum(j[None] * dg, gmin.astype(np.float32)[:, None]))
    lit0, lit1 = B32[sl] > b32[:, None], B32[(sl + 1) % S] > b32[:, None]
    dis = inside & (lit0 != lit1)
    mixed = to_np(walk.mixed).astype(int)
    starts = [to_np(v).astype(int) for v in walk.run_start]
    lengths = [to_np(v).astype(int) for v in walk.run_length]
    checked = 0
    for p in range(lanes):
        got = np.zeros(n, bool)
        for q in range(K):
            got[starts[q][p]:starts[q][p] + lengths[q][p]] = True
        assert sum(lengths[q][p] for q in range(K)) <= mixed[p]
        n_runs = np.count_nonzero(np.diff(np.concatenate([[0], got.astype(int), [0]])) == 1)
        if mixed[p] == sum(lengths[q][p] for q in range(K)):   # every run fitted in K
            assert np.array_equal(got & inside[p], dis[p]), f"lane {p}"
            checked += 1
        assert n_runs <= K
        assert mixed[p] >= dis[p].sum()
    assert checked > lanes // 2 and dis.any(axis=1).sum() > lanes // 4   # the data exercise it


@pytest.mark.parametrize("two", [False, True])
@pytest.mark.parametrize("pattern", ["spot", "texture"])
def test_traverse_weights_vs_brute_force(rng, two, pattern):
    """Spot weights (0 outside, ramps, 1 inside) and texture weights (runs of values above and
    below 1 with edges between them, and ramps)."""
    S, n, lanes, gr = 4, 128, 3000, 2.5
    B = random_B(rng, S, n)
    W = np.ones((S, n))
    for s in range(S):
        if pattern == "texture":
            cuts = np.sort(rng.integers(0, n, 6))
            for a, b in zip(cuts[:-1], cuts[1:]):
                W[s, a:b] = rng.choice([0.3, 0.7, 1.9])
        a, b = sorted(rng.integers(0, n, 2))
        W[s, :a] = 0.0
        W[s, b:] = 0.0
        k = min(int(rng.integers(1, 12)), b - a)
        W[s, a:a + k] *= np.linspace(0.1, 0.9, k)
    B = np.where(W == 0, -np.inf, B)
    rect = make_rect(B, W, gr)
    tree = build_tree(rect)
    sl, beta, gmin, gmax = random_lanes(rng, S, lanes, gr)
    f = rng.uniform(size=lanes) if two else np.zeros(lanes)
    picks = [(sl, 1.0 - f), ((sl + 1) % S, f)] if two else [(sl, np.ones(lanes))]
    ref, runs, it = check_against_brute_force(tree, rect, B, W, picks, beta, gmin, gmax, n)
    assert np.any(ref[0] > 0)


@pytest.mark.parametrize("two", [False, True])
def test_traverse_leaf_scan_is_the_tree_walk_in_fewer_nodes(rng, monkeypatch, two):
    """Weight-edge lights walk small nodes of uniform visibility and varying weight leaf by
    leaf (``LEAF_SCAN``): the sums and lit runs of the walk without it (``LEAF_SCAN = 1``),
    bitwise, the brute force's sums, no more disagreeing leaves on the same rays, and fewer
    nodes visited. Weights: ramps (a change at every leaf) and texel runs, 0 outside."""
    from epi_scatter import minmax
    S, n, lanes, gr = 4, 256, 3000, 2.5
    B = random_B(rng, S, n)
    W = np.ones((S, n))
    for s in range(S):
        cuts = np.sort(rng.integers(0, n, 8))
        for a, b in zip(cuts[:-1], cuts[1:]):
            W[s, a:b] = rng.choice([0.0, 0.3, 0.7, 1.9])
        for _ in range(3):
            a = int(rng.integers(0, n - 40))
            W[s, a:a + 40] *= np.linspace(0.05, 1.0, 40)
    B = np.where(W == 0, -np.inf, B)
    rect = replace(make_rect(B, W, gr), weight_edges=True)
    tree = build_tree(rect)
    sl, beta, gmin, gmax = random_lanes(rng, S, lanes, gr)
    f = rng.uniform(size=lanes) if two else np.zeros(lanes)
    picks = [(sl, 1.0 - f), ((sl + 1) % S, f)] if two else [(sl, np.ones(lanes))]
    got = {}
    for scan_span in (1, 8):
        monkeypatch.setattr(minmax, "LEAF_SCAN", scan_span)
        acc = tuple(dr.zeros(mi.Float, lanes) for _ in PROBES)

        def accumulate(acc, gamma, coeff, active):
            return tuple(dr.select(active, v + coeff * F(gamma), v)
                         for v, (_, _, F) in zip(acc, PROBES))
        f32 = lambda x: mi.Float(np.asarray(x, np.float32))  # noqa: E731
        walk = traverse(tree, rect, [(mi.UInt32(s.astype(np.uint32)), f32(w)) for s, w in picks],
                        f32(beta), f32(gmin), f32(gmax), acc, accumulate, 4)
        assert np.all(to_np(walk.finished))
        got[scan_span] = ([to_np(v) for v in walk.acc], to_np(walk.lit_runs), to_np(walk.mixed),
                          to_np(walk.iterations))
    (acc1, runs1, mixed1, it1), (acc8, runs8, mixed8, it8) = got[1], got[8]
    for a, b in zip(acc1 + [runs1], acc8 + [runs8]):
        assert np.array_equal(a, b)
    # disagreeing leaves: node-granular in the tree walk (a node across gamma_min counts
    # whole), the scanned leaves outside the segment are not taken
    assert np.all(mixed8 <= mixed1) and (mixed1.sum() > 0) == two
    r32 = lambda x: np.asarray(x, np.float32).astype(np.float64)  # noqa: E731
    ref = brute_traverse(r32(B), r32(W), np.float32(rect.dgamma), [(s, r32(w)) for s, w in picks],
                         r32(beta), r32(gmin), r32(gmax))[0]
    np.testing.assert_allclose(np.stack(acc8), ref, atol=1e-4)
    assert it8.sum() < 0.9 * it1.sum()


def test_traverse_all_lit_and_all_shadowed():
    n, gr = 64, 3.0
    for val in (np.inf, -np.inf, 0.5):
        rect = make_rect(np.full((1, n), val), gamma_range=gr)
        beta = np.array([0.2, 0.7])
        ints, runs, bad, it, done = run_traverse(build_tree(rect), rect,
                                                 [(np.zeros(2), np.ones(2))], beta,
                                                 np.array([0.1, 0.0]), np.array([2.0, gr]))
        lit = {np.inf: [1, 1], -np.inf: [0, 0], 0.5: [1, 0]}[val]   # 0.5: lit for beta 0.2
        np.testing.assert_allclose(ints[0], np.array(lit) * [1.9, gr], rtol=1e-6)
        assert list(runs) == lit
        assert list(it) == [1, 1]                             # decided at the root


def test_traverse_worst_case_visits_every_node():
    """Alternating lit/shadowed leaves: every node is mixed, 2n - 1 iterations, finished."""
    n = 32
    B = np.where(np.arange(n) % 2 == 0, 1.0, 0.0)[None, :]
    rect = make_rect(B)
    ints, runs, bad, it, done = run_traverse(build_tree(rect), rect, [(np.zeros(1), np.ones(1))],
                                             np.array([0.5]), np.array([0.0]),
                                             np.array([math.pi]))
    assert it[0] == 2 * n - 1 and done[0] and runs[0] == n // 2
    np.testing.assert_allclose(ints[0], [math.pi / 2], rtol=1e-5)


def _interleave(tmin, tmax):
    return mi.Float(np.stack([tmin, tmax], -1).ravel().astype(np.float32))


@pytest.mark.parametrize("corrupt", ["nan_nodes", "nan_data", "garbage"])
def test_traverse_terminates_on_corrupt_tree(rng, corrupt):
    S, n, lanes = 3, 64, 500
    B = random_B(rng, S, n)
    if corrupt == "nan_data":                                 # NaN in the rectified map itself
        B[rng.uniform(size=B.shape) < 0.2] = np.nan
    rect = make_rect(B)
    tree = build_tree(rect)
    tmin = to_np(tree.tmin).reshape(S, 2 * n)
    tmax = to_np(tree.tmax).reshape(S, 2 * n)
    if corrupt == "nan_nodes":
        internal = np.zeros(tmin.shape, bool)
        internal[:, 1:n] = rng.uniform(size=(S, n - 1)) < 0.3
        tmin[internal], tmax[internal] = np.nan, np.nan
    elif corrupt == "garbage":                                # inconsistent bounds everywhere
        tmin, tmax = rng.uniform(-2, 2, tmin.shape), rng.uniform(-2, 2, tmax.shape)
    bad_tree = MinMaxTree(_interleave(tmin, tmax), S, n)
    sl, beta, gmin, gmax = random_lanes(rng, S, lanes, math.pi)
    picks = [(sl, np.ones(lanes))]
    ints, runs, bad, it, done = run_traverse(bad_tree, rect, picks, beta, gmin, gmax)
    assert it.max() <= 2 * n and done.all()
    assert np.all(np.isfinite(ints)) and not bad.any()
    if corrupt == "nan_nodes":
        # NaN inner nodes are descended (neither lit nor shadowed): still the exact answer
        check_against_brute_force(bad_tree, rect, B, None, picks, beta, gmin, gmax, n)


# ------------------------------------------------------------------------------------------
# scan (the ablation without trees)
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("case", ["one", "two", "spot"])
def test_scan_vs_brute_force_and_traverse(rng, case):
    """scan() on a leaves-only tree finds the same lit intervals, lit runs and disagreeing
    leaves as the brute-force numpy scan and as traverse() on the full tree, visiting exactly
    the leaves that overlap [gamma_min, gamma_max] (at least one)."""
    S, n, lanes, gr = 5, 128, 3000, 2.7
    B = random_B(rng, S, n)
    W = None
    if case == "spot":
        W = np.ones((S, n))
        W[:, : n // 5], W[:, n // 5: n // 5 + 6] = 0.0, np.linspace(0.1, 0.9, 6)
        B = np.where(W == 0, -np.inf, B)
    rect = make_rect(B, W, gr)
    sl, beta, gmin, gmax = random_lanes(rng, S, lanes, gr)
    f = rng.uniform(size=lanes)
    picks = [(sl, 1.0 - f), ((sl + 1) % S, f)] if case == "two" else [(sl, np.ones(lanes))]
    ref, ref_runs, it = check_against_brute_force(build_tree(rect, leaves_only=True), rect, B, W,
                                                  picks, beta, gmin, gmax, n, walker=scan)
    tree_ints, tree_runs, *_ = run_traverse(build_tree(rect), rect, picks, beta, gmin, gmax)
    np.testing.assert_allclose(tree_ints, ref, atol=1e-4)
    assert np.array_equal(tree_runs, ref_runs)
    dg = np.float32(rect.dgamma)
    j = np.arange(n)
    g0, g1 = gmin.astype(np.float32)[:, None], gmax.astype(np.float32)[:, None]
    overlap = (np.minimum((j + 1) * dg, g1) > np.maximum(j * dg, g0)).sum(axis=1)
    assert np.all(it >= overlap) and np.all(it <= overlap + 2)   # + the leaf that ends the scan
    assert ref_runs.max() >= 3


def test_scan_walk_has_the_fields_of_traverse(rng):
    """record_runs: scan lists the same disagreeing leaves inside the segment as traverse."""
    S, n, lanes, gr, K = 4, 64, 1500, 2.9, 3
    B = random_B(rng, S, n)
    rect = make_rect(B, gamma_range=gr)
    sl, beta, gmin, gmax = random_lanes(rng, S, lanes, gr)
    f = rng.uniform(size=lanes)
    dpicks = [(mi.UInt32(s.astype(np.uint32)), mi.Float(w.astype(np.float32)))
              for s, w in ((sl, 1.0 - f), ((sl + 1) % S, f))]
    args = (mi.Float(beta.astype(np.float32)), mi.Float(gmin.astype(np.float32)),
            mi.Float(gmax.astype(np.float32)), (dr.zeros(mi.Float, lanes),),
            lambda acc, g, c, active: (dr.select(active, acc[0] + c * g, acc[0]),), K)
    a = traverse(build_tree(rect), rect, dpicks, *args)
    b = scan(build_tree(rect, leaves_only=True), rect, dpicks, *args)
    dg = np.float32(rect.dgamma)

    def leaves(walk):
        got = np.zeros((lanes, n), bool)
        st = [to_np(v).astype(int) for v in walk.run_start]
        ln = [to_np(v).astype(int) for v in walk.run_length]
        for p in range(lanes):
            for q in range(K):
                got[p, st[q][p]:st[q][p] + ln[q][p]] = True
        j = np.arange(n)
        inside = (np.minimum((j + 1) * dg, gmax.astype(np.float32)[:, None])
                  > np.maximum(j * dg, gmin.astype(np.float32)[:, None]))
        return got & inside
    fits = to_np(a.mixed_runs) <= K
    assert np.array_equal(leaves(a)[fits], leaves(b)[fits]) and fits.sum() > lanes // 2
    assert np.array_equal(to_np(a.mixed) > 0, to_np(b.mixed) > 0)
    assert np.array_equal(to_np(a.lit_runs), to_np(b.lit_runs))
    assert to_np(b.finished).all()


def _valid_B(rng, S, n):
    B = random_B(rng, S, n)
    return np.where(B == -np.inf, np.inf, B)            # point light: no -inf


@pytest.mark.parametrize("where,value", [("B", np.nan), ("B", -0.5), ("B", 4.0), ("B", -np.inf),
                                         ("node", np.nan), ("node", -1.0), ("node", np.inf),
                                         ("leaf", 0.3), ("swap", None)])
def test_corrupt_slices_flag_exactly_the_spoilt_slice(rng, where, value):
    """Valid maps and trees are never flagged; one spoilt entry flags its slice and no other."""
    S, n, bad = 6, 64, 4
    B = _valid_B(rng, S, n)
    rect = make_rect(B)
    tree = build_tree(rect)
    assert not np.any(to_np(corrupt_slices(rect, tree)))
    if where == "B":
        B2 = B.copy()
        B2[bad, 17] = value
        rect = make_rect(B2)                              # the tree stays the valid one
    else:
        nodes = to_np(tree.nodes).reshape(S, 2 * n, 2).copy()
        if where == "node":
            nodes[bad, 5, 0] = value                      # an internal node's min
        elif where == "leaf":
            nodes[bad, n + 9] = B[bad, 9] + value         # a leaf that is not its sample
        else:
            nodes[bad, 3] = nodes[bad, 3, ::-1]           # min and max exchanged
        tree = MinMaxTree(mi.Float(nodes.ravel().astype(np.float32)), S, n)
    flags = to_np(corrupt_slices(rect, tree))
    assert list(np.nonzero(flags)[0]) == [bad], flags


def test_corrupt_slices_accepts_spot_weights(rng):
    """-inf where the spot weight is 0 is valid; a weight tree changed after the build is
    not."""
    S, n = 3, 32
    B = _valid_B(rng, S, n)
    W = np.clip(rng.uniform(-0.5, 1.5, (S, n)), 0, 1)
    B = np.where(W == 0, -np.inf, B)
    rect = make_rect(B, W)
    assert not np.any(to_np(corrupt_slices(rect, build_tree(rect))))
    tree = build_tree(rect)
    nodes = to_np(tree.weights).reshape(S, 2 * n, 2).copy()
    nodes[2, 5, 1] = 7.0
    tree.weights = mi.Float(nodes.ravel().astype(np.float32))
    assert list(np.nonzero(to_np(corrupt_slices(rect, tree)))[0]) == [2]
    B[1, 4] = -np.inf
    W[1, 4] = 0.5                                          # -inf with light: invalid
    assert list(np.nonzero(to_np(corrupt_slices(make_rect(B, W), None)))[0]) == [1]
