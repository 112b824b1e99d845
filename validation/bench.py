"""Benchmarks: run time against error, peers side by side, and how the cost grows.

``python -m validation.bench sweep --mode full -o reports/bench`` (``make bench``; ``epi-scatter
bench ...`` forwards here) sweeps each method's quality knob on several scenes and writes
``bench.json``, ``bench.md`` and one ``<scene>.png`` (log-log time against relMSE) into the
output folder. ``--mode quick`` is the CI-sized smoke run (64x64, two scenes, a few points);
``--mode sun`` the sun scenes against the directional ray marcher (uniform in t: the sun has no
position for equiangular steps), ``-o reports/bench_sun``.
``python -m validation.bench frame`` times warm renders of one frame (per stage);
``python -m validation.bench floor`` a one-light frame against its floor (``floor_cost``);
``python -m validation.bench lights`` the cost of a scene's several lights against each alone,
and of a textured spot against its untextured twin (``lights_cost``);
``python -m validation.bench sun`` a sun scene's frame against shafts_point's (``sun_cost``);
``python -m validation.bench phase`` a strongly peaked HG scene against the same scene
isotropic (``phase_cost``);
``python -m validation.bench plugin`` the cost of ``mi.render`` with the ``epipolar``
integrator over ``render`` (``plugin_overhead``).

Methods (``METHODS``): ``epipolar`` (ours, ``Settings`` knobs), ``epipolar scan`` (ours with
``traversal="scan"``: the rectified map scanned leaf by leaf, no min-max tree), ``raymarch
equiangular`` / ``raymarch uniform`` (shadow-map ray marching, ``epi_scatter.raymarch``: steps
and shadow-map size), ``volpath`` (Mitsuba, ``max_depth = 2``, spp) and ``oracle``
(``validation.oracle``, quadrature steps).

Per point (one fresh child process each, ``python -m validation.bench point SPEC``):

* **time**: one warm-up render (compiles the kernels), then up to ``repeats`` timed renders
  (fewer when they exceed ``REPEAT_BUDGET_S`` together, at least one); the median, in ms.
  Ours: ``Result.timings["total"]``, the whole ``render`` call (each stage is synchronised
  with ``dr.eval`` + ``dr.sync_thread`` before its clock stops; ``image``, the rest: the
  image's checks, the numpy images); the marcher: depth + shadow map + march + its numpy
  images (same synchronisation); volpath: ``mi.render`` + ``dr.eval`` + ``dr.sync_thread``
  of the full scene and, separately, of the in-scatter-only scene (every reflectance 0),
  each with its own time;
  oracle: ``render_oracle``. Every method builds everything it needs per frame (shadow maps
  included) and reports its stages.
* **memory**: ``peak_rss_mb`` = ``ru_maxrss`` of the child after its renders, before the
  metrics (the whole process: Python, Mitsuba, the scene's BVH, numpy copies of the images;
  ``baseline_rss_mb`` of a child that only loads the scene is reported per scene), and
  ``drjit_peak_mb`` = ``dr.detail.malloc_watermark(LLVM)``, the peak of Dr.Jit's own array
  memory in that process.
* **error** against the noise-free oracle: relMSE (scale-free, ``validation.metrics``) and
  HDR-FLIP of the in-scatter and of the full image. Ours, the marcher and the oracle (which
  all sample pixel centres) against the pixel-centre oracle; volpath, which estimates the
  box-filtered pixel average, against the antialiased oracle. Committed references at 256x256
  (``validation/references``); at other resolutions the oracle is rendered once per scene
  (``validation.accuracy.oracle_images``). The oracle's own points are its convergence towards
  that reference (the 4096-step reference at 256x256).

Equal-error ratios: per method and term, the Pareto front of (time, relMSE) (the points no
other point of the method beats in both); ``peer time / our time`` at relMSE ``LEVELS`` is read
off both fronts by linear interpolation in (log error, log time), only inside the error range
that each front spans. Otherwise the ratio is "out of range"; where the measured points still
bound it (ours already below the level at its cheapest point, or the peer never reaching it)
the bound is given from measured points only (cheapest point at or below the level).

Scaling: ours at default settings, time per stage at several resolutions and slice spacings,
with the fitted exponent ``p`` of ``time ~ work^p`` (least squares in log-log) per stage.
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

from epi_scatter.cli import add_settings_arguments, settings_from_args
from validation.accuracy import ROOT, provenance, scene_path

METHODS = ("epipolar", "epipolar scan", "raymarch equiangular", "raymarch uniform", "volpath",
           "oracle")
OURS = "epipolar"
LEVELS = (1e-4, 1e-3)
TERMS = ("inscatter", "full")
REPEAT_BUDGET_S = 8.0
THIN_SHAFTS = ("shafts_point", "colonnade")   # the scenes with many thin shafts
#: the issue's targets: peer -> least ratio (thin-shaft scenes: the second value)
TARGETS = {"raymarch equiangular": (1.0, 3.0), "volpath": (1000.0, 1000.0)}
#: issue 21 ("Real time on a CPU"): peer -> {level: least ratio} on every bench scene (a mode's
#: ``level_targets`` replaces it)
LEVEL_TARGETS = {"raymarch equiangular": {"0.001": 1.5, "0.0001": 3.0}}
MARK = "BENCH_ROW "


def _points(ours, scan, equi, uni, spp, oracle):
    """(method, params) of a sweep."""
    pts = [("epipolar", p) for p in ours]
    pts += [("epipolar scan", dict(p, traversal="scan")) for p in scan]
    pts += [("raymarch equiangular", {"steps": s, "shadow_map_size": m}) for s, m in equi]
    pts += [("raymarch uniform", {"steps": s, "shadow_map_size": m}) for s, m in uni]
    pts += [("volpath", {"spp": s}) for s in spp]
    pts += [("oracle", {"steps": s}) for s in oracle]
    return pts


LADDER = [{"slice_spacing": s, "gamma_samples": g}
          for s, g in ((8.0, 64), (4.0, 128), (2.0, 256), (1.0, 512), (1.0, 1024), (0.5, 2048))]
#: coarser than the ladder, towards and above 1e-3 (so that 1e-3 is interpolated on every bench
#: scene, not bounded): wide slices, few gamma samples, rank 1; the last ones also blend edges
#: (no rays traced where slices disagree) and place epipolar samples twice as far apart
COARSE = [{"slice_spacing": 16.0, "gamma_samples": 32}, {"slice_spacing": 16.0, "gamma_samples": 32,
          "rank": 1}, {"slice_spacing": 8.0, "gamma_samples": 64, "rank": 1}] + [
    {"slice_spacing": s, "gamma_samples": g, "rank": 1, "resolve_edges": False, **extra}
    for s, g, extra in ((16.0, 32, {}), (8.0, 32, {"sample_spacing": 22.0}),
                        (16.0, 32, {"sample_spacing": 22.0}), (16.0, 16, {"sample_spacing": 22.0}))]
BLEND = [dict(p, resolve_edges=False) for p in LADDER[:3]]   # edges blended, not traced
PER_RAY = [dict(p, sample_spacing=0) for p in LADDER[:3] + BLEND]   # no epipolar sampling
MODES = {
    "full": {
        "scenes": ["shafts_point", "facing_light", "spot_window", "colonnade"],
        "res": 256, "repeats": 3,
        "points": _points(
            COARSE + LADDER + BLEND + PER_RAY + [
                {}, {"gamma_samples": 2048}, {"rank": 1}, {"rank": 2}, {"rank": 8},
                {"rectification": "resample", "shadow_map_size": 512},
                {"rectification": "resample", "shadow_map_size": 1024},
                {"slice_interpolation": "nearest"}],
            LADDER[1:5],
            [(8, 256), (16, 256), (16, 512), (32, 512), (64, 512), (64, 1024), (128, 1024),
             (256, 1024), (512, 1024), (512, 2048)],
            [(16, 512), (64, 512), (64, 1024), (256, 1024), (1024, 1024)],
            [1, 4, 16, 64, 256], [64, 256]),
        "scaling": {"scene": "shafts_point", "res": [256, 512, 1024], "repeats": 5,
                    "slice_res": 512, "slice_spacing": [2.0, 1.0, 0.5]},
    },
    "sun": {        # issue 17: ours against the directional (uniform) ray marcher
        "scenes": ["sun_forest", "sun_room", "sun_behind"],
        "res": 256, "repeats": 3,
        "points": _points(
            [{"slice_spacing": s, "gamma_samples": g} for s, g in (
                (32.0, 16), (16.0, 32), (8.0, 64), (4.0, 64), (4.0, 128), (4.0, 256),
                (2.0, 512), (1.0, 1024), (1.0, 2048), (0.5, 2048), (1.0, 4096))]
            + [{}, {"gamma_samples": 2048}, {"gamma_samples": 4096}],
            [], [],
            [(8, 256), (16, 512), (32, 512), (64, 1024), (128, 1024), (256, 2048),
             (512, 2048), (1024, 2048), (2048, 4096)], [], []),
        "targets": {"raymarch uniform": (1.0, 1.0)},   # the sun's marcher is uniform in t
        "scaling": {"scene": "sun_forest", "res": [256, 512], "repeats": 3,
                    "slice_res": 256, "slice_spacing": [2.0, 1.0]},
    },
    "quick": {
        "scenes": ["shafts_point", "facing_light"],
        "res": 64, "repeats": 3,
        "points": _points([LADDER[1], LADDER[3], {}], [LADDER[3]],
                          [(8, 256), (32, 512), (128, 512)], [(32, 512)], [1, 4], [64]),
        "scaling": {"scene": "shafts_point", "res": [64, 128], "repeats": 3,
                    "slice_res": 128, "slice_spacing": [2.0, 1.0]},
    },
}


def _distinct(points):
    """``points`` (method, params) without those whose ``Settings`` equal an earlier one's."""
    from epi_scatter import Settings
    seen, out = [], []
    for m, p in points:
        if (m, Settings(**p)) not in seen:
            seen.append((m, Settings(**p)))
            out.append((m, p))
    return out


#: the presets sweep (``presets``' input): ours alone on the full mode's scenes, its points,
#: a grid of slice spacing x gamma samples, and 2048 samples with finer epipolar sampling
#: (towards 1e-5)
MODES["presets"] = dict(
    MODES["full"], points=_distinct(
        [pt for pt in MODES["full"]["points"] if pt[0] == OURS] + [
            (OURS, {"slice_spacing": s, "gamma_samples": g}) for s in (16.0, 8.0, 4.0, 2.0, 1.0)
            for g in (128, 256, 512, 1024, 2048)] + [
            (OURS, dict(p, gamma_samples=2048)) for p in (
                {"sample_spacing": 0}, {"sample_spacing": 0, "resolve_edges": False},
                {"sample_spacing": 4.0}, {"sample_tolerance": 0.05},
                {"slice_spacing": 4.0, "sample_spacing": 0},
                {"slice_spacing": 4.0, "sample_spacing": 0, "resolve_edges": False})] + [
            (OURS, {"gamma_samples": 4096, "sample_spacing": 0})]),
    scaling={"scene": "shafts_point", "res": [256], "repeats": 3, "slice_res": 256,
             "slice_spacing": []})

def knob(method: str, params: dict) -> str:
    """A short label of a point's settings."""
    if method in ("epipolar", "epipolar scan"):
        p = {k: v for k, v in params.items() if k != "traversal"}
        return ", ".join(f"{k}={v}" for k, v in p.items()) or "default"
    if method.startswith("raymarch"):
        return f"{params['steps']} steps, map {params['shadow_map_size']}"
    if method == "volpath":
        return f"{params['spp']} spp"
    return f"{params['steps']} steps" if method == "oracle" else "scene only"


# ------------------------------------------------------------------------------------------
# One point, measured in its own process
# ------------------------------------------------------------------------------------------
def _timed(run, warm, repeats: int):
    """``warm()`` (compiles), then up to ``repeats`` runs (within REPEAT_BUDGET_S, at least
    one): the median of each timing key (ms), the last run's images, the number of runs."""
    warm()
    runs, spent = [], 0.0
    while len(runs) < repeats and (not runs or spent < REPEAT_BUDGET_S):
        t0 = time.perf_counter()
        runs.append(run())
        spent += time.perf_counter() - t0
    ms = {k: 1e3 * float(np.median([r[0][k] for r in runs])) for k in runs[-1][0]}
    return ms, runs[-1][1], runs[-1][2], len(runs)


def _runner(setup, method: str, params: dict):
    """``run() -> (timings in s, inscatter, full)`` of one method, its warm-up (``run`` itself
    but for volpath above 16 spp: a 16-spp render, the same kernels) and what it adds to its
    row."""
    import drjit as dr
    import mitsuba as mi
    extra = {}
    if method in ("epipolar", "epipolar scan"):
        from epi_scatter import Settings, render
        settings = Settings(**params)

        def run():
            r = render(setup, settings)
            extra.update(slices=int(r.stages["rectified"].shape[0]) if "rectified" in r.stages
                         else 0, mean_iterations=float(np.mean(r.stages.get("iterations", 0))))
            return r.timings, r.inscatter, r.image
        return run, run, extra
    if method.startswith("raymarch"):
        from epi_scatter.raymarch import render_raymarch

        def run():
            img, ins, t = render_raymarch(setup, params["steps"], params["shadow_map_size"],
                                          method.split()[1])
            return t, ins, img
        return run, run, extra
    if method == "volpath":
        from validation.ground_truth import blacken_surfaces, volpath_integrator
        from validation.oracle import file_setup
        # the scene file itself: the renderer's setup of a bounded fog is a copy without the bound
        lit, dark = file_setup(setup), file_setup(setup)
        blacken_surfaces(dark.scene)
        integ = volpath_integrator()
        seed = [0]

        def one(scene, spp=params["spp"]):
            t0 = time.perf_counter()
            img = mi.render(scene, integrator=integ, spp=spp, seed=seed[0])
            dr.eval(img)
            dr.sync_thread()
            return time.perf_counter() - t0, np.asarray(img, np.float32)[..., :3]

        def run():
            seed[0] += 1
            tf, full = one(lit.scene)
            ti, ins = one(dark.scene)
            return {"full": tf, "inscatter": ti}, ins, full
        return run, (run if params["spp"] <= 16 else
                     lambda: (one(lit.scene, 16), one(dark.scene, 16))), extra
    if method == "oracle":
        from validation.oracle import file_setup, render_oracle
        oracle = file_setup(setup)             # as for volpath

        def run():
            t0 = time.perf_counter()
            o = render_oracle(oracle, steps=params["steps"])
            return {"total": time.perf_counter() - t0}, o.inscatter, o.full
        return run, run, extra
    raise ValueError(f"method {method!r}: supported: {', '.join(METHODS)}")


def measure(spec: dict) -> dict:
    """One point: ``spec`` = {scene, res, method, params, repeats, references} (see module);
    ``references`` maps "px"/"aa" to {term: EXR path}; empty or None: no error (scaling)."""
    import drjit as dr
    from epi_scatter import load_scene
    from epi_scatter.exr import read_exr
    from validation import metrics
    method, params = spec["method"], spec["params"]
    if spec.get("threads"):
        dr.set_thread_count(spec["threads"])
    setup = load_scene(scene_path(spec["scene"]), res=spec["res"])
    row = {"scene": spec["scene"], "res": spec["res"], "method": method,
           "knob": knob(method, params), "params": params, "threads": dr.thread_count()}
    if method == "baseline":                   # only the scene: the process's own memory
        row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return row
    run, warm, extra = _runner(setup, method, params)
    ms, ins, full, n = _timed(run, warm, spec["repeats"])
    row.update(extra, repeats=n, stages_ms=ms,
               peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
               drjit_peak_mb=dr.detail.malloc_watermark(dr.JitBackend.LLVM) / 2 ** 20)
    total = ms.get("total", ms.get("full"))
    row["time_ms"] = {"inscatter": ms.get("inscatter", total), "full": total}
    refs = spec.get("references")
    if refs:
        kind = "aa" if method == "volpath" else "px"
        row["reference"] = refs[kind]["source"]
        row["errors"] = {}
        for term, img in (("inscatter", ins), ("full", full)):
            ref = read_exr(refs[kind][term])
            row["errors"][term] = {m: float(metrics.compute(m, ref, img))
                                   for m in ("relmse", "flip")}
    return row


def run_point(spec: dict) -> dict:
    """``measure(spec)`` in a fresh Python process (own memory peak, no state from others)."""
    proc = subprocess.run([sys.executable, "-m", "validation.bench", "point", json.dumps(spec)],
                          cwd=ROOT, capture_output=True, text=True)
    rows = [ln[len(MARK):] for ln in proc.stdout.splitlines() if ln.startswith(MARK)]
    if proc.returncode or not rows:
        raise RuntimeError(f"bench point {spec['scene']} {spec['method']} {spec['params']} "
                           f"failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(rows[-1])


def references(stem: str, res: int, cache: str) -> dict:
    """{"px"|"aa": {"full", "inscatter": EXR path, "source"}} for ``stem`` at ``res``: the
    committed oracle images, or (another resolution) the oracle rendered now into ``cache``."""
    from epi_scatter import load_scene
    from epi_scatter.exr import write_exr
    from validation.accuracy import REFERENCE_DIR, oracle_images
    out = {}
    for kind, aa in (("px", False), ("aa", True)):
        base = os.path.join(REFERENCE_DIR, stem, f"{stem}_oracle_{kind}_")
        paths = {t: base + f"{t}.exr" for t in TERMS}
        setup = load_scene(scene_path(stem), res=res)
        full, ins, source = oracle_images(setup, stem, aa)
        if not source.startswith("oracle computed now"):
            out[kind] = dict(paths, source=source)
            continue
        paths = {t: os.path.join(cache, f"{stem}_{res}_oracle_{kind}_{t}.exr") for t in TERMS}
        write_exr(paths["full"], full)
        write_exr(paths["inscatter"], ins)
        out[kind] = dict(paths, source=source)
    return out


# ------------------------------------------------------------------------------------------
# Curves: Pareto fronts, time at equal error, ratios, growth
# ------------------------------------------------------------------------------------------
def pareto_front(points):
    """Indices of the (time, error) points that no other point beats in both (strictly in
    one), sorted by time: along the front time rises and error falls."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], math.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def time_at_error(front, level: float):
    """Time at error ``level`` on a front ``[(time, error), ...]`` (time rising, error falling),
    by linear interpolation of log time in log error; None outside the errors the front spans."""
    for (t0, e0), (t1, e1) in zip(front, front[1:]):
        if e1 <= level <= e0:
            if e0 == e1:
                return t0
            f = math.log(level / e0) / math.log(e1 / e0)
            return math.exp(math.log(t0) + f * math.log(t1 / t0))
    if len(front) == 1 and front[0][1] == level:
        return front[0][0]
    return None


def cheapest_at(points, level: float):
    """Smallest time among the points with error <= level (None: no such point)."""
    ts = [t for t, e in points if e <= level]
    return min(ts) if ts else None


def ratio_at(ours, peer, level: float) -> dict:
    """Peer time / our time at equal ``level`` from two point lists [(time, error), ...]."""
    f_ours = [ours[i] for i in pareto_front(ours)]
    f_peer = [peer[i] for i in pareto_front(peer)]
    t_o, t_p = time_at_error(f_ours, level), time_at_error(f_peer, level)
    if t_o is not None and t_p is not None:
        return {"ratio": t_p / t_o, "ours_ms": t_o, "peer_ms": t_p, "status": "interpolated"}
    out = {"ratio": None, "ours_ms": t_o, "peer_ms": t_p, "status": "out of range", "bound": None}
    c_o, c_p = cheapest_at(ours, level), cheapest_at(peer, level)
    ours_t = t_o if t_o is not None else c_o        # c_o: an upper bound of our time
    if t_o is None and c_o is not None and t_p is not None:      # ours below it everywhere
        out["bound"] = {"ratio_at_least": t_p / c_o, "why": "ours is below the level at its "
                        f"cheapest point ({c_o:.1f} ms)"}
    elif c_p is None and ours_t is not None:                     # the peer never reaches it
        best_t, best_e = f_peer[-1]
        out["bound"] = {"ratio_at_least": best_t / ours_t, "why": "the peer's most accurate "
                        f"point ({best_e:.2g} at {best_t:.0f} ms) is still above the level"}
    elif c_o is None and (t_p if t_p is not None else c_p) is not None:  # we never reach it
        best_t, best_e = f_ours[-1]
        out["bound"] = {"ratio_at_most": (t_p if t_p is not None else c_p) / best_t,
                        "why": f"our most accurate point ({best_e:.2g} at {best_t:.0f} ms) is "
                        "still above the level"}
    return out


def growth_exponent(work, times) -> float:
    """p of times ~ work^p, least squares in log-log."""
    return float(np.polyfit(np.log(work), np.log(times), 1)[0])


def _curves(rows, scene, term):
    """{method: [(time ms, relMSE), ...]} of a scene (points with error > 0 only)."""
    out = {}
    for r in rows:
        if r["scene"] == scene and "errors" in r and r["errors"][term]["relmse"] > 0:
            out.setdefault(r["method"], []).append((r["time_ms"][term],
                                                    r["errors"][term]["relmse"]))
    return out


def ratios(rows, scenes) -> dict:
    """{scene: {term: {peer: {level: ratio_at(...)}}}} against ``OURS``."""
    out = {}
    for s in scenes:
        for term in TERMS:
            c = _curves(rows, s, term)
            if OURS not in c:
                continue
            out.setdefault(s, {})[term] = {
                m: {f"{lv:g}": ratio_at(c[OURS], pts, lv) for lv in LEVELS}
                for m, pts in c.items() if m != OURS}
    return out


def scaling_summary(rows) -> dict:
    """Exponents per stage against pixels (resolution rows) and slices (spacing rows)."""
    out = {}
    for key, work in (("resolution", lambda r: r["res"] ** 2), ("slices", lambda r: r["slices"])):
        sel = sorted((r for r in rows if r["sweep"] == key), key=work)
        if len(sel) < 2:
            continue
        stages = [k for k in sel[0]["stages_ms"] if all(k in r["stages_ms"] for r in sel)]
        out[key] = {k: growth_exponent([work(r) for r in sel],
                                       [max(r["stages_ms"][k], 1e-3) for r in sel])
                    for k in stages}
        if key == "resolution":
            res = {r["res"]: r["stages_ms"]["total"] for r in sel}
            if 512 in res and 1024 in res:
                out["ratio_1024_512"] = res[1024] / res[512]
            if 512 in res:
                out["frame_512_ms"] = res[512]
    return out


# ------------------------------------------------------------------------------------------
# Outputs
# ------------------------------------------------------------------------------------------
def _atomic(path, write):
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=os.path.splitext(path)[1], dir=folder)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)                                # mkstemp's 0600 is for secrets
        os.replace(tmp, path)
    except BaseException:
        os.remove(tmp)
        raise


def plot(rows, scene, path):
    """Log-log time against relMSE (in-scatter, full): every point faint, each method's front
    as a line, the front over all methods ringed, the two ratio levels dotted."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    colours = dict(zip(METHODS, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    for ax, term in zip(axes, TERMS):
        c = _curves(rows, scene, term)
        allpts = []
        for m, pts in c.items():
            f = [pts[i] for i in pareto_front(pts)]
            ax.scatter(*zip(*pts), s=14, alpha=0.35, color=colours[m])
            ax.plot(*zip(*f), "o-", ms=4, color=colours[m], label=m)
            allpts += pts
        g = [allpts[i] for i in pareto_front(allpts)]
        if g:
            ax.plot(*zip(*g), "o", ms=11, mfc="none", mec="k", label="Pareto front (all)")
        for lv in LEVELS:
            ax.axhline(lv, ls=":", color="grey", lw=1)
        ax.set(xscale="log", yscale="log", xlabel="median warm time per frame (ms)",
               ylabel=f"{term} relMSE vs oracle", title=f"{scene}: {term}")
        ax.grid(True, which="both", alpha=0.2)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    _atomic(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    plt.close(fig)


def _fmt_ratio(r) -> str:
    if r["status"] == "interpolated":
        return f"{r['ratio']:.3g}x"
    b = r.get("bound")
    if not b:
        return "out of range"
    op, v = (">=", b["ratio_at_least"]) if "ratio_at_least" in b else ("<=", b["ratio_at_most"])
    return f"out of range ({op} {v:.3g}x: {b['why']})"


def _verdict(r, goal: float) -> tuple[str, str]:
    """(measured, verdict) of a ratio ``r`` (``ratio_at``) against the least ratio ``goal``:
    met, missed (by how much), or undecided (out of range and no bound that decides it)."""
    b = r.get("bound") or {}
    if r["ratio"] is not None:
        return f"{r['ratio']:.3g}x", ("met" if r["ratio"] >= goal else
                                      f"missed (ours {goal / r['ratio']:.2g}x too slow)")
    if "ratio_at_least" in b and b["ratio_at_least"] >= goal:
        return f">= {b['ratio_at_least']:.3g}x", "met (bound)"
    if "ratio_at_most" in b and b["ratio_at_most"] < goal:
        return f"<= {b['ratio_at_most']:.3g}x", "missed (bound)"
    return _fmt_ratio(r), "undecided (out of range)"


def target_lines(doc) -> list[str]:
    """Each target of the mode's ``targets`` (default ``TARGETS``; in-scatter, both levels),
    judged by ``_verdict``."""
    out = []
    for s, terms in doc["ratios"].items():
        for peer, (need, thin) in doc["config"].get("targets", TARGETS).items():
            goal = thin if s in THIN_SHAFTS else need
            for lv, r in terms["inscatter"].get(peer, {}).items():
                got, verdict = _verdict(r, goal)
                out.append(f"| {s} | {peer} | {lv} | >= {goal:g}x | {got} | {verdict} |")
    return out


def level_target_lines(doc) -> list[str]:
    """Each target of the mode's ``level_targets`` (default ``LEVEL_TARGETS``: a least ratio
    per in-scatter level, on every scene), judged by ``_verdict``."""
    out = []
    for s, terms in doc["ratios"].items():
        for peer, goals in doc["config"].get("level_targets", LEVEL_TARGETS).items():
            for lv, r in terms["inscatter"].get(peer, {}).items():
                if lv in goals:
                    got, verdict = _verdict(r, goals[lv])
                    out.append(f"| {s} | {peer} | {lv} | >= {goals[lv]:g}x | {got} | {verdict} |")
    return out


def _write(path, text):
    with open(path, "w") as f:
        f.write(text)


def markdown(doc) -> str:
    rows, cfg = doc["rows"], doc["config"]
    stages = list(dict.fromkeys(k for r in doc["scaling"] for k in r["stages_ms"]))
    prov = doc["provenance"]
    ls = ["# Run time against error: ours beside the peers", "",
          f"Produced by `{doc['command']}` (mode {doc['mode']}, {cfg['res']}x{cfg['res']}, commit "
          f"{prov['commit']}, {prov['cores']} cores, 1-minute load average "
          f"{prov.get('load_1min', 'not recorded')} at the start; times are medians of warm runs "
          "and ratios come from the same run). Method, timing, "
          "memory and reference: `validation/bench.py`'s docstring. Time = whole frame "
          "(every stage the method needs, shadow maps included).", ""]
    if "cluster" in doc:
        c = doc["cluster"]
        ls += [f"On Dask ({c['what']}): each scene's points in one task on one worker, with "
               "that worker's share of its cores; times are comparable within a scene, not "
               "with a run in one process.", ""]
    ls += ["## Peer time / our time at equal in-scatter relMSE", "",
          "| scene | peer | at 1e-4 | at 1e-3 |", "|---|---|---|---|"]
    for s, terms in doc["ratios"].items():
        for m, lv in terms["inscatter"].items():
            ls.append(f"| {s} | {m} | {_fmt_ratio(lv['0.0001'])} | {_fmt_ratio(lv['0.001'])} |")
    ls += ["", "Same for the full image:", "", "| scene | peer | at 1e-4 | at 1e-3 |",
           "|---|---|---|---|"]
    for s, terms in doc["ratios"].items():
        for m, lv in terms["full"].items():
            ls.append(f"| {s} | {m} | {_fmt_ratio(lv['0.0001'])} | {_fmt_ratio(lv['0.001'])} |")
    ls += ["", "## Targets (in-scatter relMSE; not enforced by tests)", "",
           "| scene | peer | level | target | measured | verdict |", "|---|---|---|---|---|---|"]
    ls += target_lines(doc)
    level = level_target_lines(doc)
    if level:
        ls += ["", "## Issue 21 targets: per level, on every scene (in-scatter relMSE; not "
               "enforced by tests)", "", "| scene | peer | level | target | measured | verdict |",
               "|---|---|---|---|---|---|"] + level
    ls += ["", "## Where our time goes (default settings, median ms per stage)", "",
           "| scene | " + " | ".join(stages) + " |", "|---|" + "---|" * len(stages)]
    from epi_scatter import Settings
    for r in rows:
        if r["method"] == OURS and Settings(**r["params"]) == Settings():
            ls.append(f"| {r['scene']} | " + " | ".join(
                f"{r['stages_ms'][k]:.1f}" if k in r["stages_ms"] else "-" for k in stages) + " |")
    ls += ["", "## Every point", "",
           "| scene | method | knob | ms (in-scatter / full) | in-scatter relMSE | FLIP | "
           "full relMSE | FLIP | peak RSS MB | Dr.Jit peak MB | stages ms |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "errors" not in r:
            continue
        e = r["errors"]
        st = ", ".join(f"{k} {v:.1f}" for k, v in r["stages_ms"].items() if k != "total")
        ls.append(f"| {r['scene']} | {r['method']} | {r['knob']} | {r['time_ms']['inscatter']:.1f}"
                  f" / {r['time_ms']['full']:.1f} | {e['inscatter']['relmse']:.2e} | "
                  f"{e['inscatter']['flip']:.4f} | {e['full']['relmse']:.2e} | "
                  f"{e['full']['flip']:.4f} | {r['peak_rss_mb']:.0f} | {r['drjit_peak_mb']:.0f} | "
                  f"{st} |")
    ls += ["", "Baseline RSS of a process that only loads the scene: " + ", ".join(
        f"{r['scene']} {r['peak_rss_mb']:.0f} MB" for r in doc["baselines"]) + ".", "",
           "## Scaling (ours, default settings)", "",
           f"Scene {cfg['scaling']['scene']}; median ms per stage (-: stage not run).", "",
           "| sweep | res | slice spacing | slices | " + " | ".join(stages) + " |",
           "|---|---|---|---|" + "---|" * len(stages)]
    for r in doc["scaling"]:
        ls.append(f"| {r['sweep']} | {r['res']}x{r['res']} | "
                  f"{r['params'].get('slice_spacing', 'default')} | {r['slices']} | "
                  + " | ".join(f"{r['stages_ms'][k]:.1f}" if k in r["stages_ms"] else "-"
                               for k in stages) + " |")
    sm = doc["scaling_summary"]
    for key, what in (("resolution", "pixels"), ("slices", "slices")):
        if key in sm:
            ls += ["", f"Fitted exponent p of time ~ {what}^p: " + ", ".join(
                f"{k} {v:.2f}" for k, v in sm[key].items()) + "."]
    if "ratio_1024_512" in sm:
        ls += ["", f"512x512 frame {sm['frame_512_ms']:.1f} ms (target <= 80 ms); 1024x1024 / "
               f"512x512 = {sm['ratio_1024_512']:.2f} (target <= 4.5)."]
    return "\n".join(ls) + "\n"


def _uncommitted() -> list[str]:
    """Tracked files that differ from the commit (the measured code is the working tree)."""
    out = subprocess.run(["git", "status", "--porcelain", "-uno"], cwd=ROOT, text=True,
                         capture_output=True).stdout
    return [ln[3:] for ln in out.splitlines()]


def scene_points(task: dict) -> list[dict]:
    """The rows of ``task["specs"]`` (one scene's points, or the scaling points) in order, in
    this process: each point in its own child (``run_point``) with this process's Dr.Jit
    thread count as ``threads`` (on a cluster worker: its share of the cores)."""
    import drjit as dr
    from tqdm import tqdm
    return [run_point(dict(spec, threads=dr.thread_count()))
            for spec in tqdm(task["specs"], desc=task["name"], unit="point", leave=False,
                             disable=not task["progress"])]


def sweep(mode: str = "full", output: str = os.path.join(ROOT, "reports", "bench"),
          config: dict | None = None, progress: bool = True, cluster=None) -> dict:
    """Run the sweep of ``MODES[mode]`` (or ``config``) and write bench.json/.md and PNGs.

    One task per scene (``scene_points``: its baseline, ours and every peer, in the shuffled
    order) and one for the scaling points, in this process or on ``cluster`` (a
    ``validation.cluster.Connection``): the times that a ratio divides then come from one
    worker, one machine and thread count. (A task per point cannot be kept on one worker:
    Dask's work stealing moves tasks with loose worker restrictions, and strict ones would
    wait forever for a worker that died.) Each row names its ``worker``; times on a cluster
    are those of a worker's share of its cores, not comparable with a run in one process."""
    from validation.cluster import completed
    if config is None and mode not in MODES:
        raise ValueError(f"mode {mode!r}: supported: {', '.join(MODES)}")
    cfg = config or MODES[mode]
    for s in cfg["scenes"] + [cfg["scaling"]["scene"]]:
        scene_path(s)                                       # unknown scenes fail before work
    for m, _ in cfg["points"]:
        if m not in METHODS:
            raise ValueError(f"method {m!r}: supported: {', '.join(METHODS)}")
    t_start = time.perf_counter()
    sc = cfg["scaling"]
    specs = [("resolution", r, {}) for r in sc["res"]]
    specs += [("slices", sc["slice_res"], {"slice_spacing": v}) for v in sc["slice_spacing"]]
    if cluster:      # the oracle cache must be where the workers read: in the output folder
        os.makedirs(output, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=output if cluster else None) as cache:
        jobs = [(s, m, p) for s in cfg["scenes"] for m, p in cfg["points"]]
        # interleaved (fixed seed): a stretch of load from other jobs hits every method alike
        jobs = [jobs[i] for i in np.random.default_rng(1).permutation(len(jobs))]
        refs = {s: references(s, cfg["res"], cache) for s in cfg["scenes"]}
        tasks = [{"name": s, "progress": progress and not cluster, "specs": [
            {"scene": s, "res": cfg["res"], "method": "baseline", "params": {}}] + [
            {"scene": s, "res": cfg["res"], "method": m, "params": p, "repeats": cfg["repeats"],
             "references": refs[s]} for js, m, p in jobs if js == s]} for s in cfg["scenes"]]
        tasks.append({"name": "scaling", "progress": progress and not cluster, "specs": [
            {"scene": sc["scene"], "res": res, "method": OURS, "params": p,
             "repeats": sc["repeats"]} for _, res, p in specs]})
        done = [None] * len(tasks)
        for i, out, worker in completed(scene_points, tasks, cluster, desc="bench scenes",
                                        unit="scene", progress=progress,
                                        labels=[f"bench {t['name']}" for t in tasks]):
            done[i] = [dict(r, worker=worker) for r in out] if cluster else out
    baselines = [d[0] for d in done[:-1]]
    rows = [r for d in done[:-1] for r in d[1:]]
    scaling = [dict(r, sweep=key) for r, (key, _, _) in zip(done[-1], specs)]
    order = {(s, m, json.dumps(p)): i for i, (s, (m, p)) in enumerate(
        (s, pt) for s in cfg["scenes"] for pt in cfg["points"])}
    rows.sort(key=lambda r: order[(r["scene"], r["method"], json.dumps(r["params"]))])
    doc = {"mode": mode if config is None else "custom",
           "command": f"python -m validation.bench sweep --mode {mode} -o "
                      f"{os.path.relpath(output, ROOT)}",
           "config": cfg, "levels": list(LEVELS), "repeat_budget_s": REPEAT_BUDGET_S,
           "provenance": dict(provenance(), uncommitted=_uncommitted()), "rows": rows,
           "baselines": baselines,
           "ratios": ratios(rows, cfg["scenes"]), "scaling": scaling,
           "scaling_summary": scaling_summary(scaling),
           "seconds": round(time.perf_counter() - t_start, 1)}
    if cluster:
        doc["command"] += f" --cluster {cluster.spec.text}"
        doc["cluster"] = {"what": cluster.describe(),
                          "workers": {t["name"]: d[0]["worker"] for t, d in zip(tasks, done)}}
    _atomic(os.path.join(output, "bench.json"), lambda p: _write(p, json.dumps(doc, indent=1)))
    write_report(doc, output)
    return doc


def frame(scene: str = "shafts_point", res: int = 512, repeats: int = 10,
          settings=None, moving: bool = False) -> dict:
    """Median/min/max ms per stage of ``repeats`` warm renders of ``scene`` at ``res``^2;
    ``total``: the whole frame (``Result.timings``: the stages and ``image``, what runs
    outside their clocks), ``wall``: the ``render`` call timed from outside.

    ``moving``: each render sees the scene from a new camera position on the 10-degree orbit
    of ``validation.skips`` (random, so that no kernel cache has seen its constants): the
    times include compiling what the new frame does not reuse."""
    from epi_scatter import Settings, load_scene, render
    from validation.skips import SEQUENCE_FRAMES, orbiter
    setup = load_scene(scene_path(scene), res=res)
    settings = settings or Settings()
    move, rng = orbiter(setup), np.random.default_rng()
    render(setup, settings)                                  # compile
    runs = []
    for _ in range(repeats):                  # keep the timings only: a Result holds ~100 MB
        view = move(rng.uniform(0, SEQUENCE_FRAMES - 1)) if moving else setup
        t0 = time.perf_counter()
        result = render(view, settings)
        runs.append({**result.timings, "wall": time.perf_counter() - t0})
    stats = {k: {"median": 1e3 * float(np.median([t[k] for t in runs])),
                 "min": 1e3 * float(min(t[k] for t in runs)),
                 "max": 1e3 * float(max(t[k] for t in runs))} for k in runs[0]}
    return {"scene": scene, "resolution": res, "repeats": repeats, "moving": moving,
            "stages_ms": stats,
            "skipped": result.skipped,
            "settings": {k: str(v) for k, v in vars(settings).items()}, "provenance": provenance()}


def plugin_overhead(scene: str = "shafts_point", res: int = 512, repeats: int = 15,
                    settings=None) -> dict:
    """Warm wall ms (median of ``repeats`` rounds, each way once per round, in alternating
    order) of one frame through ``mi.render`` with the ``epipolar`` integrator (the image a
    TensorXf, evaluated) and through ``render`` (the image numpy), from the same loaded
    Mitsuba scene; ``overhead`` = mi.render / render - 1; ``paired_difference_ms``: the
    median of the rounds' differences (less exposed to a load that drifts between rounds)."""
    import drjit as dr
    import mitsuba as mi

    from epi_scatter import Settings, render
    from epi_scatter.integrator import properties
    settings = settings or Settings()
    loaded = mi.load_file(scene_path(scene), res=str(res), optimize=False)
    plugin = mi.load_dict(properties(settings))

    def through_mi():
        dr.eval(image := mi.render(loaded, integrator=plugin))
        dr.sync_thread()
        return image

    ways = {"mi.render": through_mi, "render": lambda: render(loaded, settings).image}
    times = {k: [] for k in ways}
    for i in range(repeats + 1):               # the first round compiles
        for k in list(ways)[::1 if i % 2 else -1]:
            t = time.perf_counter()
            ways[k]()
            times[k].append(time.perf_counter() - t)
    ms = {k: 1e3 * float(np.median(t[1:])) for k, t in times.items()}
    paired = 1e3 * float(np.median(np.subtract(times["mi.render"], times["render"])[1:]))
    return {"scene": scene, "resolution": res, "repeats": repeats, "wall_ms": ms,
            "overhead": ms["mi.render"] / ms["render"] - 1, "paired_difference_ms": paired,
            "settings": {k: str(v) for k, v in vars(settings).items()},
            "provenance": provenance()}


def floor_cost(scene: str = "shafts_point", res: int = 512, repeats: int = 10) -> dict:
    """Warm ms (medians of ``repeats`` rounds, the two in turns, Dr.Jit synchronised) of the
    default frame of a one-light ``scene`` and of its floor: the depth stage (camera rays and
    the shaded, shadowed surface) plus one unshadowed table lookup per camera ray over its
    whole segment (``radiance.integrate`` without rectified map or trees: the closed form
    ``G(u_max) - G(u_min)`` of every ray), on the same frame's slices and tables (built once,
    outside the clock). ``frame / floor`` is what the visibility and everything else cost."""
    import drjit as dr

    from epi_scatter import Settings, load_scene, render
    from epi_scatter.depth import trace_camera
    from epi_scatter.epipolar import gamma_at, make_frame, screen_slices, view_angles
    from epi_scatter.lowrank import build_tables
    from epi_scatter.radiance import integrate
    setup = load_scene(scene_path(scene), res=res)
    cam, light, med, settings = setup.camera, setup.light, setup.medium, Settings()
    sensor = setup.scene.sensors()[0]
    frame = make_frame(cam.origin, light.position)
    slices = screen_slices(frame, cam, sensor, None, settings.slice_spacing)
    tables = build_tables(med.sigma_t, frame.D, med.g, slices.beta_range)

    def floor():
        t0 = time.perf_counter()
        rays = trace_camera(setup)
        beta, alpha = view_angles(frame, rays.direction)
        ins = integrate(frame, slices, None, None, tables, med.sigma_s * light.intensity, beta,
                        alpha, gamma_at(beta, rays.start, frame.D),
                        gamma_at(beta, rays.depth, frame.D), skip_uniform=True)
        dr.eval(ins.radiance, rays.surface)
        dr.sync_thread()
        return time.perf_counter() - t0

    def whole():
        t0 = time.perf_counter()
        render(setup, settings)                 # synchronised before it returns
        return time.perf_counter() - t0
    times = {"frame": [], "floor": []}
    for _ in range(repeats + 1):               # the first round compiles
        times["frame"].append(whole())
        times["floor"].append(floor())
    ms = {k: 1e3 * float(np.median(v[1:])) for k, v in times.items()}
    return {"scene": scene, "resolution": res, "repeats": repeats, "ms": ms,
            "frame_over_floor": ms["frame"] / ms["floor"], "provenance": provenance()}


def untextured_twin(light):
    """The spot light of a textured spot's emitter without its texture (position, axis, cone
    and intensity of the emitter), or None for other lights."""
    from epi_scatter.lights import SpotLight, TexturedLight
    from epi_scatter.scene import read_vector
    if not isinstance(light, TexturedLight) or light.kind != "spot":
        return None
    import mitsuba as mi
    p = mi.traverse(light.emitter)
    cutoff = math.radians(float(p["cutoff_angle"][0]))
    beam = min(math.radians(float(p["beam_width"][0])), cutoff * (1 - 1e-6))
    return SpotLight(light.id, light.position, read_vector(p["intensity.value"]), light.axis,
                     cutoff, beam)


def in_turns(variants: dict, settings, repeats: int, last: dict | None = None) -> dict:
    """Median warm ``Result.timings["total"]`` (ms; each stage Dr.Jit synchronised) of each
    of ``variants`` (name -> ``SceneSetup`` rendered with ``settings``, or -> (SceneSetup,
    Settings) with its own, or -> a function that loads a SceneSetup), rendered once per
    round in turns over ``repeats`` rounds after one that compiles; ``last``, if given,
    receives each one's last in-scatter (numpy).

    A function is called anew in every round and its scene rendered once untimed before the
    timed frame, then dropped before the next variant's: Dr.Jit traces every live shape of
    the process in each symbolic call, so a frame timed while another scene is loaded pays
    for that scene's shapes too (``scripts/live_shapes.py`` measures it). Variants that
    share one Mitsuba scene need no function."""
    from epi_scatter import render
    times = {k: [] for k in variants}
    for _ in range(repeats + 1):               # the first round compiles
        for k, v in variants.items():
            if callable(v):
                setup = v()
                render(setup, settings)
                r = render(setup, settings)
                del setup
            else:
                r = render(*(v if isinstance(v, tuple) else (v, settings)))
            times[k].append(r.timings["total"])
            if last is not None:
                last[k] = r.inscatter
            del r
    return {k: 1e3 * float(np.median(t[1:])) for k, t in times.items()}


def phase_cost(scene: str, res: int = 512, repeats: int = 10, settings=None) -> dict:
    """Warm total ms (``in_turns``) of ``scene``'s frame with its HG phase and with the same
    scene isotropic (g = 0: the uniform kernel grid); ``ratio`` = HG / isotropic (issue 20's
    cost criterion for the phase-peak grid: at most 1.5)."""
    from dataclasses import replace

    from epi_scatter import Settings, load_scene
    settings = settings or Settings()
    setup = load_scene(scene_path(scene), res=res)
    g = setup.medium.g
    ms = in_turns({f"g = {g:g}": setup, "g = 0": replace(setup, medium=replace(setup.medium, g=0.0))},
                  settings, repeats)
    return {"scene": scene, "resolution": res, "repeats": repeats, "g": g, "total_ms": ms,
            "ratio": ms[f"g = {g:g}"] / ms["g = 0"],
            "settings": {k: str(v) for k, v in vars(settings).items()},
            "provenance": provenance()}


SUN_PEER = "shafts_point"   # issue 17: the sun forest's frame no slower than this one's


def sun_cost(scene: str, res: int = 512, repeats: int = 10, settings=None) -> dict:
    """Warm total ms (``in_turns``, each scene loaded alone in its turn) of ``scene``'s frame
    and of SUN_PEER's at the same size; ``ratio`` = scene / SUN_PEER (issue 17's criterion for
    sun_forest: at most 1)."""
    from epi_scatter import Settings, load_scene
    settings = settings or Settings()
    ms = in_turns({sc: functools.partial(load_scene, scene_path(sc), res=res)
                   for sc in (scene, SUN_PEER)}, settings, repeats)
    return {"scene": scene, "resolution": res, "repeats": repeats, "total_ms": ms,
            "ratio": ms[scene] / ms[SUN_PEER],
            "settings": {k: str(v) for k, v in vars(settings).items()},
            "provenance": provenance()}


def lights_cost(scene: str, res: int = 256, repeats: int = 7, settings=None) -> dict:
    """Warm total ms (median of ``repeats`` rounds, each variant once per round, in turns) of
    ``scene`` with all its lights, with each light alone (``SceneSetup.lights`` of one: its
    pass and its surface term), and with each textured spot replaced by its
    ``untextured_twin``; ratios ``all / sum(alone)`` and ``textured / untextured``."""
    from dataclasses import replace

    from epi_scatter import Settings, load_scene
    settings = settings or Settings()
    setup = load_scene(scene_path(scene), res=res)
    variants = {"all": setup, **{f"alone {lt.id}": replace(setup, lights=(lt,))
                                 for lt in setup.lights}}
    twins = {lt.id: untextured_twin(lt) for lt in setup.lights}
    variants.update({f"untextured {k}": replace(setup, lights=(t,)) for k, t in twins.items()
                     if t is not None})
    ms = in_turns(variants, settings, repeats)
    alone = sum(v for k, v in ms.items() if k.startswith("alone "))
    return {"scene": scene, "resolution": res, "repeats": repeats, "total_ms": ms,
            "all_over_sum_alone": ms["all"] / alone,
            "textured_over_untextured": {k: ms[f"alone {k}"] / ms[f"untextured {k}"]
                                         for k, t in twins.items() if t is not None},
            "settings": {k: str(v) for k, v in vars(settings).items()},
            "provenance": provenance()}


# ------------------------------------------------------------------------------------------
# Presets: the cheapest settings of a sweep that reach each level on every scene
# ------------------------------------------------------------------------------------------
PRESET_BY = ("sum", "max")   # cost of a setting: the sum of its scenes' times, or the slowest
PRESET_REPEATS = 7           # rounds of the candidates' renders in turns (after one compiling)
#: fields that a preset may not take: with slice edges blended, not traced, 2048 samples and
#: every ray integrated reached 7.1e-6 on the bench scenes but lost accuracy without a
#: warning elsewhere (``epi-scatter accuracy --gamma-samples 2048 --resolve-edges false
#: --sample-spacing 0 -o reports/presets_accuracy_blended``: chromatic_back in-scatter relMSE
#: 1.9e-3, sun_behind 5.3e-3, against the defaults' 1.8e-5 and 9.7e-6; the visibility check
#: warns of those now, with thin margins: fog_box_window's 1.21e-3 at a figure of 2.7e-4)
PRESET_EXCLUDED = {"resolve_edges": False}


def _overrides(params: dict) -> dict:
    """The fields of ``params`` that differ from ``Settings()``'s, in field order."""
    import dataclasses

    from epi_scatter import Settings
    default, given = Settings(), Settings(**params)
    return {f.name: getattr(given, f.name) for f in dataclasses.fields(Settings)
            if getattr(given, f.name) != getattr(default, f.name)}


def preset_candidates(doc) -> list[dict]:
    """OURS's settings in sweep ``doc`` measured on every one of its scenes, in the sweep's
    order: {params (the fields besides the defaults), knob, sweep: {scene: {relmse, flip,
    ms}}} (in-scatter relMSE and FLIP against the oracle, whole-frame median ms)."""
    scenes = doc["config"]["scenes"]
    by = {}
    for r in doc["rows"]:
        if r["method"] == OURS and "errors" in r:
            key = json.dumps(_overrides(r["params"]))
            by.setdefault(key, {})[r["scene"]] = {
                "relmse": r["errors"]["inscatter"]["relmse"],
                "flip": r["errors"]["inscatter"]["flip"], "ms": r["time_ms"]["full"]}
    return [{"params": json.loads(k), "knob": knob(OURS, json.loads(k)),
             "sweep": {s: per[s] for s in scenes}}
            for k, per in by.items() if set(per) >= set(scenes)]


def preset_pool(doc, loosest: float) -> list[dict]:
    """The ``preset_candidates`` of sweep ``doc`` that reach ``loosest`` on every scene and
    take no field value of ``PRESET_EXCLUDED``."""
    return [c for c in preset_candidates(doc) if _worst(c) <= loosest and not any(
        c["params"].get(k, not v) == v for k, v in PRESET_EXCLUDED.items())]


def _worst(c) -> float:
    """A candidate's largest in-scatter relMSE over its scenes, sweep and ``again`` both."""
    return max(v["relmse"] for m in ("sweep", "again") for v in c.get(m, {}).values())


def _cost(c, by: str) -> float:
    """A candidate's cost: the sum or max of its scenes' ms (``again``'s where measured)."""
    ms = [v["ms"] for v in c.get("again", c["sweep"]).values()]
    return sum(ms) if by == "sum" else max(ms)


def select_presets(cands: list, levels: dict, by: str = "sum") -> dict:
    """{name: choice} for each ``levels`` entry (name -> in-scatter relMSE): among ``cands``
    (``preset_candidates``, maybe with ``again``) those whose relMSE is <= level on every
    scene, the cheapest by ``by`` ("sum" of the scenes' ms or "max", the slowest scene's;
    ties: the first). A choice: the candidate's params, knob, sum_ms, max_ms, ``reaching``
    (how many candidates reach the level, of ``candidates``) and ``by_other`` (the params
    that the other cost picks); where none reaches it, ``params`` None and ``closest`` (the
    knob and worst relMSE of the candidate of least worst relMSE)."""
    if by not in PRESET_BY:
        raise ValueError(f"--by {by!r}: supported: {', '.join(PRESET_BY)}")
    other = "max" if by == "sum" else "sum"
    out = {}
    for name, level in levels.items():
        ok = [c for c in cands if _worst(c) <= level]
        if not ok:
            c = min(cands, key=_worst)
            out[name] = {"level": level, "params": None, "reaching": 0,
                         "candidates": len(cands),
                         "closest": {"knob": c["knob"], "worst": _worst(c)}}
            continue
        best = min(ok, key=lambda c: _cost(c, by))
        out[name] = {"level": level, "params": best["params"], "knob": best["knob"],
                     "sum_ms": _cost(best, "sum"), "max_ms": _cost(best, "max"),
                     "reaching": len(ok), "candidates": len(cands),
                     "by_other": min(ok, key=lambda c: _cost(c, other))["params"]}
    return out


def time_candidates(cands: list, scenes, res: int, repeats: int = PRESET_REPEATS) -> None:
    """Add ``again`` = {scene: {relmse, flip, ms}} to each of ``cands``: per scene, every
    candidate rendered in turns (``in_turns``: median ms of ``repeats`` rounds, so that a
    stretch of load from other jobs hits all alike), its last in-scatter against the committed
    oracle reference (relMSE, FLIP)."""
    from epi_scatter import Settings, load_scene
    from epi_scatter.exr import read_exr
    from validation import metrics
    with tempfile.TemporaryDirectory() as cache:
        for s in scenes:
            ref = read_exr(references(s, res, cache)["px"]["inscatter"])
            setup, last = load_scene(scene_path(s), res=res), {}
            ms = in_turns({i: (setup, Settings(**c["params"])) for i, c in enumerate(cands)},
                          None, repeats, last)
            for i, c in enumerate(cands):
                c.setdefault("again", {})[s] = {
                    "relmse": float(metrics.compute("relmse", ref, last[i])),
                    "flip": float(metrics.compute("flip", ref, last[i])), "ms": ms[i]}


def presets(sweep_json: str, output: str, by: str = "sum",
            repeats: int = PRESET_REPEATS) -> dict:
    """Choose ``epi_scatter.PRESET_LEVELS``' presets from the sweep ``sweep_json``: its
    settings that reach the loosest level on every scene (``preset_candidates``), rendered
    again in turns (``time_candidates``), ``select_presets`` on both; write ``output``.json
    and .md."""
    from epi_scatter.pipeline import PRESET_LEVELS
    if by not in PRESET_BY:
        raise ValueError(f"--by {by!r}: supported: {', '.join(PRESET_BY)}")
    if repeats < 1:
        raise ValueError(f"--repeats {repeats}: must be >= 1")
    with open(sweep_json) as f:
        sweep_doc = json.load(f)
    if "rows" not in sweep_doc or "config" not in sweep_doc:
        raise ValueError(f"{sweep_json}: not a bench sweep's bench.json (no rows or config)")
    cfg = sweep_doc["config"]
    loosest = max(PRESET_LEVELS.values())
    cands = preset_pool(sweep_doc, loosest)
    if not cands:
        raise ValueError(f"{sweep_json}: no {OURS} setting (but those with "
                         f"{PRESET_EXCLUDED}) reaches in-scatter relMSE {loosest:g} on every "
                         f"scene ({', '.join(cfg['scenes'])})")
    t0 = time.perf_counter()
    time_candidates(cands, cfg["scenes"], cfg["res"], repeats)
    doc = {"command": f"python -m validation.bench presets {os.path.relpath(sweep_json, ROOT)}"
                      f" --by {by} --repeats {repeats} -o {os.path.relpath(output, ROOT)}",
           "sweep": {"path": os.path.relpath(sweep_json, ROOT), "command": sweep_doc["command"],
                     "provenance": sweep_doc["provenance"], "scenes": cfg["scenes"],
                     "res": cfg["res"], "settings": len(preset_candidates(sweep_doc))},
           "by": by, "repeats": repeats, "levels": PRESET_LEVELS, "excluded": PRESET_EXCLUDED,
           "presets": select_presets(cands, PRESET_LEVELS, by), "candidates": cands,
           "seconds": round(time.perf_counter() - t0, 1),
           "provenance": dict(provenance(), uncommitted=_uncommitted())}
    _atomic(output + ".json", lambda p: _write(p, json.dumps(doc, indent=1)))
    _atomic(output + ".md", lambda p: _write(p, presets_markdown(doc)))
    return doc


def presets_markdown(doc) -> str:
    """reports/presets.md of a ``presets`` document."""
    sw, other = doc["sweep"], "max" if doc["by"] == "sum" else "sum"
    what = {"sum": "the sum of the scenes' frame times", "max": "the slowest scene's frame time"}
    lv = max(doc["levels"].values())
    ls = ["# Settings presets from the bench sweep", "",
          f"Produced by `{doc['command']}` (commit {doc['provenance']['commit']}, "
          f"{doc['seconds']:.0f} s) from the sweep `{sw['command']}` (commit "
          f"{sw['provenance']['commit']}, {sw['res']}x{sw['res']}, {sw['settings']} settings of "
          f"ours on {', '.join(sw['scenes'])}). The {len(doc['candidates'])} settings that reach "
          f"in-scatter relMSE {lv:g} on every scene in the sweep (but those with "
          f"{', '.join(f'{k}={v}' for k, v in doc['excluded'].items())}: "
          "`validation.bench.PRESET_EXCLUDED` says why) are rendered again, per scene "
          f"in turns ({doc['repeats']} rounds after one that compiles; "
          f"{doc['provenance']['cores']} cores, 1-minute load average "
          f"{doc['provenance'].get('load_1min', 'not recorded')} at the start: medians, "
          "comparable within a scene of this run); their error against the committed oracle "
          "references is measured again. Each preset: the cheapest of the settings whose "
          "relMSE, in the sweep and again, is at most its level on every scene, cheapest by "
          f"{what[doc['by']]} in turns. `epi_scatter.PRESETS` holds them "
          "(`Settings.preset(name)`, `--preset NAME`); `tests/test_bench.py` checks that it "
          "equals this choice.", "",
          f"| preset | level | settings (besides the defaults) | reaching | sum ms | max ms | "
          f"by {other} |", "|---|---|---|---|---|---|---|"]
    for name, c in doc["presets"].items():
        if c["params"] is None:
            ls.append(f"| {name} | {c['level']:g} | none of the {c['candidates']} settings "
                      f"reaches it (closest: {c['closest']['knob']}, worst relMSE "
                      f"{c['closest']['worst']:.2e}) | 0 | - | - | - |")
            continue
        same = "same" if c["by_other"] == c["params"] else knob(OURS, c["by_other"])
        ls.append(f"| {name} | {c['level']:g} | {c['knob']} | {c['reaching']} of "
                  f"{c['candidates']} | {c['sum_ms']:.1f} | {c['max_ms']:.1f} | {same} |")
    scenes = sw["scenes"]
    ls += ["", "Every candidate: in-scatter relMSE again (the sweep's where it differs) and ms "
           "in turns, per scene; sum and max of the ms.", "",
           "| settings | " + " | ".join(scenes) + " | sum ms | max ms | presets |",
           "|---|" + "---|" * (len(scenes) + 3)]
    for c in sorted(doc["candidates"], key=lambda c: _cost(c, doc["by"])):
        cells = []
        for s in scenes:
            a, w = c["again"][s], c["sweep"][s]
            cells.append(f"{a['relmse']:.2e}" + ("" if w["relmse"] == a["relmse"] else
                                                 f" (sweep {w['relmse']:.2e})")
                         + f", {a['ms']:.1f} ms")
        names = [n for n, p in doc["presets"].items() if p["params"] == c["params"]]
        ls.append(f"| {c['knob']} | " + " | ".join(cells) + f" | {_cost(c, 'sum'):.1f} | "
                  f"{_cost(c, 'max'):.1f} | {', '.join(names)} |")
    return "\n".join(ls) + "\n"

def write_report(doc, output):
    """bench.md and the PNGs of a sweep's ``doc`` into ``output`` (also from a saved JSON)."""
    _atomic(os.path.join(output, "bench.md"), lambda p: _write(p, markdown(doc)))
    for s in doc["config"]["scenes"]:
        plot(doc["rows"], s, os.path.join(output, f"{s}.png"))


def _print_ratios(doc):
    for s, terms in doc["ratios"].items():
        for m, lv in terms["inscatter"].items():
            print(f"{s:14s} {m:22s} in-scatter: at 1e-4 {_fmt_ratio(lv['0.0001'])}; "
                  f"at 1e-3 {_fmt_ratio(lv['0.001'])}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m validation.bench",
                                 description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("sweep", help="time against error of every method, ratios, scaling")
    p.add_argument("--mode", default="full", choices=sorted(MODES))
    p.add_argument("-o", "--output", default=os.path.join(ROOT, "reports", "bench"),
                   help="output folder (bench.json, bench.md, <scene>.png)")
    from validation.cluster import HELP as CLUSTER_HELP
    p.add_argument("--cluster", help=CLUSTER_HELP + " (one task per scene: its points on one "
                   "worker)")
    p = sub.add_parser("report", help="rewrite bench.md and the PNGs from a sweep's bench.json")
    p.add_argument("json", help="bench.json of a sweep (outputs go next to it)")
    p = sub.add_parser("frame", help="warm stage times of one frame")
    p.add_argument("--scene", default="shafts_point")
    p.add_argument("--res", type=int, default=512)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--moving", action="store_true",
                   help="a new camera position per render (times include compiling)")
    p.add_argument("-o", "--output", help="also write the result as JSON here")
    add_settings_arguments(p)
    p = sub.add_parser("floor", help="a one-light frame against its floor (depth + one "
                                     "unshadowed table lookup per ray)")
    p.add_argument("--scene", default="shafts_point")
    p.add_argument("--res", type=int, default=512)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("-o", "--output", help="also write the result as JSON here")
    for name, what, scenes, res, repeats in (
            ("lights", "several lights against each alone; textured spots against their "
             "untextured twins", ["two_lights", "gobo_spot"], 256, 7),
            ("phase", "a strongly peaked HG scene against the same scene isotropic (the "
             "phase-peak grid's cost)", ["forward_fog", "backward_fog"], 512, 10),
            ("sun", f"a sun scene's frame against {SUN_PEER}'s", ["sun_forest"], 512, 10)):
        p = sub.add_parser(name, help=what)
        p.add_argument("--scenes", nargs="+", default=scenes)
        p.add_argument("--res", type=int, default=res)
        p.add_argument("--repeats", type=int, default=repeats)
        p.add_argument("-o", "--output", help="also write the results as JSON here")
        add_settings_arguments(p)
    p = sub.add_parser("plugin", help="mi.render with the epipolar integrator against render")
    p.add_argument("--scene", default="shafts_point")
    p.add_argument("--res", type=int, default=512)
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("-o", "--output", help="also write the result as JSON here")
    add_settings_arguments(p)
    p = sub.add_parser("presets", help="the Settings presets from a sweep: the cheapest "
                       "settings that reach each level on every scene, rendered again")
    p.add_argument("json", help="bench.json of a sweep (python -m validation.bench sweep "
                   "--mode presets -o reports/presets_sweep)")
    p.add_argument("--by", default="sum", choices=PRESET_BY,
                   help="a setting's cost: the sum of its scenes' times, or the slowest's")
    p.add_argument("--repeats", type=int, default=PRESET_REPEATS,
                   help="rounds of the candidates' renders in turns, per scene")
    p.add_argument("-o", "--output", default=os.path.join(ROOT, "reports", "presets"),
                   help="path without extension (default reports/presets)")
    p = sub.add_parser("point", help="(internal) measure one point, print it as JSON")
    p.add_argument("spec")
    args = ap.parse_args(argv)
    import epi_scatter  # noqa: F401  (selects LLVM and the variant)
    try:
        if args.command == "point":
            print(MARK + json.dumps(measure(json.loads(args.spec))), flush=True)
        elif args.command == "report":
            with open(args.json) as f:
                write_report(json.load(f), os.path.dirname(os.path.abspath(args.json)))
        elif args.command == "presets":
            out = presets(args.json, os.path.abspath(args.output), args.by, args.repeats)
            for name, c in out["presets"].items():
                print(f"{name} (<= {c['level']:g}): " + (
                    f"{c['knob']}, {c['sum_ms']:.1f} ms summed over the scenes"
                    if c["params"] is not None else "no setting of the sweep reaches it"))
            print(f"wrote {args.output}.json, .md")
        elif args.command == "floor":
            out = floor_cost(args.scene, args.res, args.repeats)
            print(f"{out['scene']} {out['resolution']}^2: frame {out['ms']['frame']:.1f} ms, "
                  f"floor {out['ms']['floor']:.1f} ms, frame / floor "
                  f"{out['frame_over_floor']:.2f}")
            if args.output:
                _atomic(args.output, lambda p: _write(p, json.dumps(out, indent=2)))
        elif args.command == "lights":
            out = [lights_cost(sc, args.res, args.repeats, settings_from_args(args))
                   for sc in args.scenes]
            for doc in out:
                print(f"{doc['scene']}: " + ", ".join(f"{k} {v:.1f} ms" for k, v in
                                                      doc["total_ms"].items())
                      + f"; all / sum(alone) {doc['all_over_sum_alone']:.2f}" + "".join(
                          f"; {k} textured / untextured {r:.2f}"
                          for k, r in doc["textured_over_untextured"].items()))
            if args.output:
                _atomic(args.output, lambda p: _write(p, json.dumps(out, indent=2)))
        elif args.command in ("phase", "sun"):
            cost = phase_cost if args.command == "phase" else sun_cost
            out = [cost(sc, args.res, args.repeats, settings_from_args(args))
                   for sc in args.scenes]
            for doc in out:
                print(f"{doc['scene']} {doc['resolution']}^2: " + ", ".join(
                    f"{k} {v:.1f} ms" for k, v in doc["total_ms"].items())
                    + f"; ratio {doc['ratio']:.2f}")
            if args.output:
                _atomic(args.output, lambda p: _write(p, json.dumps(out, indent=2)))
        elif args.command == "plugin":
            out = plugin_overhead(args.scene, args.res, args.repeats, settings_from_args(args))
            print(", ".join(f"{k} {v:.1f} ms" for k, v in out["wall_ms"].items())
                  + f" (medians of {args.repeats}); overhead {100 * out['overhead']:+.1f} %, "
                  f"median paired difference {out['paired_difference_ms']:+.1f} ms")
            if args.output:
                _atomic(args.output, lambda p: _write(p, json.dumps(out, indent=2)))
        elif args.command == "sweep":
            from validation.cluster import connect
            with connect(args.cluster) as cluster:
                doc = sweep(args.mode, os.path.abspath(args.output), cluster=cluster)
            _print_ratios(doc)
            print(f"wrote {args.output}/bench.json, bench.md, *.png ({doc['seconds']:.0f} s)")
        else:
            out = frame(args.scene, args.res, args.repeats, settings_from_args(args),
                        args.moving)
            for k, v in out["stages_ms"].items():
                print(f"{k:12s} median {v['median']:8.1f} ms   (min {v['min']:.1f}, "
                      f"max {v['max']:.1f})")
            for k, why in out["skipped"].items():
                print(f"skipped {k}: {why}")
            if args.output:
                _atomic(args.output, lambda p: _write(p, json.dumps(out, indent=2)))
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"bench {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
