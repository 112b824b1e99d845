"""Where a warm frame's time goes: ``python -m validation.profile shafts_point --res 16 -o
reports/profile_16`` writes ``profile_16.json`` and ``profile_16.md``; ``--images OUT.npz``
and ``--compare A.npz B.npz``: the bitwise check of two versions' images (``images``).

After two untimed renders (compiling what the frame needs), three passes over ``repeats``
warm renders of the same frame (``render(setup, settings)``, one light's or several; with
``--moving`` each from a new camera position, so that what a new view compiles is counted):

* **wall**: plain renders, the frame as a caller sees it (median ms).
* **instrumented**: the same renders with Dr.Jit's kernel history on and the host waits timed.
  Each frame is cut into the windows that end at the pipeline's stage laps
  (``pipeline._Clock.lap``, which evaluates and synchronises the stage; a window holds what
  ran since the previous lap of any pass, the time outside the stage clocks included) and a
  ``tail`` after the last lap (the images copied to numpy, the result assembled). Per window:
  ``wall`` ms; ``launches`` by kernel type (``dr.kernel_history``); ``device`` = their summed
  ``execution_time``; ``codegen`` = the summed time Dr.Jit took to generate and look up each
  JIT kernel (``codegen_time``, paid on every launch even when the kernel is cached);
  ``compile`` = the backend's compile time of kernels not found in the cache (``misses``;
  ``disk``: those loaded from Dr.Jit's kernel cache on disk, not compiled, their loading time
  not in the history);
  ``waits`` = the time spent inside the calls that make the host wait for the device
  (``dr.eval``, ``dr.sync_thread``, the reductions ``dr.max/min/sum/count/any/all``,
  ``dr.compress``, and ``np.asarray``/``np.array`` of a Dr.Jit array: the count in
  ``wait_calls``; the kernels such a call launches run inside it); ``python`` = wall - waits:
  Python and Dr.Jit tracing outside those calls (kernels launched by an implicit read, such as
  indexing an unevaluated array, are counted here). Each stage's row is its window in the
  frame where that stage was fastest (the least disturbed by other work on a shared
  machine; within a row python + waits = wall), the totals their sums: a lower envelope of
  the frame, reported with the median and minimum of the instrumented frames' walls.
* **cProfile**: the Python functions with the largest own time (``tottime``, which holds the
  Dr.Jit calls made from them: nanobind functions are not profiled on their own), as shares
  of the profiled frames' total (cProfile slows Python down: shares only).
"""
from __future__ import annotations

import argparse
import contextlib
import cProfile
import functools
import json
import os
import pstats
import sys
import time
from collections import Counter

import numpy as np

from epi_scatter.cli import add_settings_arguments, settings_from_args
from validation.accuracy import ROOT, provenance, scene_path

WAIT_CALLS = ("eval", "sync_thread", "max", "min", "sum", "count", "any", "all", "compress")
TOP_FUNCTIONS = 15
TAIL = "tail"


class _Recorder:
    """Kernel history and host waits, cut into stage windows (see module docstring)."""

    def __init__(self):
        self.windows, self._open = [], self._fresh()

    @staticmethod
    def _fresh():
        return {"waits": 0.0, "wait_calls": 0, "t0": time.perf_counter()}

    def waited(self, seconds: float):
        self._open["waits"] += seconds
        self._open["wait_calls"] += 1

    def close(self, name: str):
        import drjit as dr
        w, now = self._open, time.perf_counter()
        kernels = dr.kernel_history()
        jit = [k for k in kernels if k["type"] == dr.KernelType.JIT]
        self.windows.append({
            "stage": name, "wall": now - w.pop("t0"), **w,
            "launches": dict(Counter(k["type"].name for k in kernels)),
            "device": 1e-3 * sum(k.get("execution_time", 0.0) for k in kernels),
            "codegen": 1e-3 * sum(k.get("codegen_time", 0.0) for k in jit),
            "compile": 1e-3 * sum(k.get("backend_time", 0.0) for k in jit if not k["cache_hit"]),
            "misses": sum(1 for k in jit if not k["cache_hit"]),
            "disk": sum(1 for k in jit if k["cache_disk"])})
        self._open = self._fresh()


@contextlib.contextmanager
def _instrumented(recorder: _Recorder):
    """Kernel history on, the waiting calls timed and each stage lap closing a window, for
    the duration; everything restored after."""
    import drjit as dr

    from epi_scatter import pipeline

    def timed(f, only_drjit=False):
        @functools.wraps(f)
        def call(*args, **kwargs):
            if only_drjit and not (args and dr.is_array_v(args[0])):
                return f(*args, **kwargs)
            t = time.perf_counter()
            try:
                return f(*args, **kwargs)
            finally:
                recorder.waited(time.perf_counter() - t)
        return call

    lap = pipeline._Clock.lap

    def closing_lap(clock, name, *values):
        lap(clock, name, *values)
        recorder.close(name)

    saved = [(dr, n, getattr(dr, n)) for n in WAIT_CALLS] + \
        [(np, n, getattr(np, n)) for n in ("asarray", "array")] + \
        [(pipeline._Clock, "lap", lap)]
    flag = dr.flag(dr.JitFlag.KernelHistory)
    try:
        for owner, name, f in saved[:-1]:
            setattr(owner, name, timed(f, only_drjit=owner is np))
        pipeline._Clock.lap = closing_lap
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        dr.kernel_history()                          # drop what came before
        yield
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, flag)
        for owner, name, f in saved:
            setattr(owner, name, f)


def _frame_windows(render_once) -> tuple[list, float]:
    """(windows, wall seconds) of one instrumented render."""
    rec = _Recorder()
    with _instrumented(rec):
        t0 = time.perf_counter()
        rec._open["t0"] = t0
        render_once()
        rec.close(TAIL)
        return rec.windows, time.perf_counter() - t0


FIELDS = ("wall", "python", "waits", "device", "codegen", "compile")
COUNTS = ("wait_calls", "misses", "disk")


def _stages(windows: list) -> dict:
    """Per stage of one frame's windows (in their order; a stage met twice, e.g. once per
    light, summed): each field in ms, launches by type and the counts."""
    out = {}
    for w in windows:
        a = out.setdefault(w["stage"], {**{f"{k}_ms": 0.0 for k in FIELDS},
                                        "launches": Counter(), **{k: 0 for k in COUNTS}})
        for k in FIELDS:
            a[f"{k}_ms"] += 1e3 * (w["wall"] - w["waits"] if k == "python" else w[k])
        a["launches"].update(w["launches"])
        for k in COUNTS:
            a[k] += w[k]
    for a in out.values():
        a["launches"] = dict(sorted(a["launches"].items()))
        a["launches_total"] = sum(a["launches"].values())
    return out


def _summarise(frames: list) -> dict:
    """Per stage (in the first frame's order) its row from the frame where it was fastest,
    and the totals of those rows."""
    per = [_stages(w) for w in frames]
    out = {name: min((p[name] for p in per if name in p), key=lambda r: r["wall_ms"])
           for name in per[0]}
    total = {k: sum(s[k] for s in out.values())
             for k in [f"{f}_ms" for f in FIELDS] + ["launches_total", *COUNTS]}
    return {"stages": out, "total": total}


def _hot_functions(render_once, frames: int, next_view) -> list:
    """The ``TOP_FUNCTIONS`` functions of largest own time over ``frames`` renders under
    cProfile (``next_view()`` before each, outside the profile): name, calls per frame, share
    of the profiled total."""
    prof = cProfile.Profile()
    for _ in range(frames):
        next_view()
        prof.enable()
        render_once()
        prof.disable()
    stats = pstats.Stats(prof).stats
    total = sum(v[2] for v in stats.values())
    rows = sorted(stats.items(), key=lambda kv: -kv[1][2])[:TOP_FUNCTIONS]
    return [{"function": f"{os.path.relpath(f, ROOT) if f.startswith(ROOT) else f}:{line}"
                         f"({name})",
             "calls_per_frame": v[1] / frames, "share": v[2] / total}
            for (f, line, name), v in rows]


def profile(scene: str = "shafts_point", res: int = 16, repeats: int = 20,
            settings=None, moving: bool = False) -> dict:
    """The module docstring's three passes over ``scene`` at ``res`` (film width; its
    height in proportion), ``repeats`` frames each; ``moving``: each frame from a new camera
    position (random, on the orbit of ``validation.skips``, as ``bench frame --moving``; the
    new scene setup made outside the clock)."""
    if repeats < 1:
        raise ValueError(f"repeats={repeats}: must be >= 1")
    from epi_scatter import Settings, load_scene, render
    from validation.skips import SEQUENCE_FRAMES, orbiter
    setup = load_scene(scene_path(scene), res=res)
    settings = settings or Settings()
    move, rng = orbiter(setup), np.random.default_rng()
    views = []

    def render_once():
        return render(views.pop() if views else setup, settings)

    def next_view():
        if moving:
            views.append(move(rng.uniform(0, SEQUENCE_FRAMES - 1)))
    render_once()
    render_once()                                     # warm: compiled, caches filled
    walls = []
    for _ in range(repeats):
        next_view()
        t = time.perf_counter()
        render_once()
        walls.append(time.perf_counter() - t)
    frames, inst = [], []
    for _ in range(repeats):
        next_view()
        windows, wall = _frame_windows(render_once)
        frames.append(windows)
        inst.append(wall)
    return {"scene": scene, "resolution": res, "pixels": setup.camera.width * setup.camera.height,
            "repeats": repeats, "wall_ms": 1e3 * float(np.median(walls)),
            "wall_min_ms": 1e3 * float(np.min(walls)),
            "instrumented_wall_ms": {"median": 1e3 * float(np.median(inst)),
                                     "min": 1e3 * float(np.min(inst))},
            **_summarise(frames),
            "moving": moving,
            "hot_functions": _hot_functions(render_once, max(1, min(repeats, 5)), next_view),
            "settings": {k: str(v) for k, v in vars(settings).items()},
            "provenance": provenance()}


#: (scene, width) rendered by ``images``: point, spot, two lights, gobo, sun and fog
#: volume, no shape, HG fog
IMAGE_SCENES = (("shafts_point", 32), ("spot_window", 48), ("two_lights", 40),
                ("gobo_spot", 32), ("colonnade", 64), ("sun_forest", 32), ("open_fog", 32),
                ("forward_fog", 40))


def images(path: str) -> int:
    """Render each of ``IMAGE_SCENES`` with one and 2 x 2 rays per pixel, twice each (the
    second render warm: caches and frozen functions replayed), into the npz ``path``; to
    compare the images of two versions of the code bitwise (``--compare``). The version is
    the ``epi_scatter`` imported; in a checkout of another one, ``PYTHONPATH=. python -c
    'import runpy, sys; sys.argv[1:] = ["--images", "old.npz"]; runpy.run_path(
    "THIS/validation/profile.py", run_name="__main__")'`` (run as a script, this file's
    name would hide the standard ``profile``). Returns the number of images."""
    from epi_scatter import Settings, load_scene, render
    out = {}
    for stem, res in IMAGE_SCENES:
        for sub in (1, 2):
            setup = load_scene(scene_path(stem), res=res)
            for k in range(2):
                out[f"{stem}_{res}_{sub}_{k}"] = render(setup, Settings(subpixels=sub)).image
    np.savez(path, **out)
    return len(out)


def differing(a: str, b: str) -> list:
    """The names of the images that differ (or are in one npz only) between ``a`` and
    ``b``, with the largest absolute difference."""
    with np.load(a) as x, np.load(b) as y:
        return [(k, float(np.abs(x[k] - y[k]).max()) if k in x and k in y else None)
                for k in sorted(set(x) | set(y))
                if k not in x or k not in y or not np.array_equal(x[k], y[k])]


AB_COMMANDS = {"f16": "frame 16^2, still", "f16m": "frame 16^2, camera moving",
               "floor512": "frame / floor 512^2", "f512m": "frame 512^2, camera moving"}


def ab_summary(folder: str) -> dict:
    """``scripts/fixed_cost_ab.sh``'s JSON files in ``folder`` summarised: per command and
    checkout the median over rounds of each round's median ms (``total`` of the stages;
    for the floor: frame / floor) and its minimum over rounds; after / before of the
    medians. Writes ``summary.json`` and ``summary.md`` there."""
    import glob
    out = {}
    for cmd, what in AB_COMMANDS.items():
        row = {"what": what}
        for name in ("before", "after"):
            vals = []
            for f in sorted(glob.glob(os.path.join(folder, f"{name}_{cmd}_*.json"))):
                with open(f) as fh:
                    d = json.load(fh)
                vals.append(d["frame_over_floor"] if cmd == "floor512"
                            else d["stages_ms"]["total"]["median"])
            if not vals:
                raise FileNotFoundError(f"{folder}: no {name}_{cmd}_*.json")
            row[name] = {"median": float(np.median(vals)), "min": float(np.min(vals)),
                         "rounds": len(vals)}
        row["after_over_before"] = row["after"]["median"] / row["before"]["median"]
        out[cmd] = row
    ls = ["# Fixed cost of a frame, before and after (one sitting, rounds alternating)", "",
          f"`scripts/fixed_cost_ab.sh` on shafts_point; {out['f16']['before']['rounds']} rounds."
          " Milliseconds are per-round medians (the stages' total), then their median and "
          "minimum over the rounds; the floor row is frame / floor. The machine was shared "
          f"and loaded (load averages per round in `load.txt`): read the ratios.", "",
          "| measure | before median | before min | after median | after min | after / before |",
          "|---|---|---|---|---|---|"]
    for row in out.values():
        b, a = row["before"], row["after"]
        ls.append(f"| {row['what']} | {b['median']:.2f} | {b['min']:.2f} | {a['median']:.2f} | "
                  f"{a['min']:.2f} | {row['after_over_before']:.2f} |")
    from validation.bench import _atomic, _write
    _atomic(os.path.join(folder, "summary.json"), lambda p: _write(p, json.dumps(out, indent=1)))
    _atomic(os.path.join(folder, "summary.md"), lambda p: _write(p, "\n".join(ls) + "\n"))
    return out


def markdown(doc) -> str:
    """The profile as a Markdown report."""
    t = doc["total"]
    moving = " --moving" if doc["moving"] else ""
    ls = [f"# Profile of a warm frame: {doc['scene']} at {doc['resolution']} px "
          f"({doc['pixels']} pixels){', camera moving' if moving else ''}", "",
          f"{doc['repeats']} frames, `python -m validation.profile {doc['scene']} "
          f"--res {doc['resolution']} --repeats {doc['repeats']}{moving}` (commit "
          f"{doc['provenance']['commit']}, {doc['provenance']['cores']} cores; the machine may "
          "have been shared: read the shares, not the milliseconds). Fields: "
          "`validation/profile.py`'s docstring.", "",
          f"Frame {doc['wall_ms']:.2f} ms plain (median; fastest {doc['wall_min_ms']:.2f} ms), "
          f"{doc['instrumented_wall_ms']['median']:.2f} ms instrumented (median; fastest "
          f"{doc['instrumented_wall_ms']['min']:.2f} ms). Each stage at its fastest, summed: "
          f"{t['wall_ms']:.2f} ms, of which Python and tracing "
          f"{t['python_ms']:.2f} ms, host waits "
          f"{t['waits_ms']:.2f} ms ({t['wait_calls']:.0f} calls), holding device "
          f"{t['device_ms']:.2f} ms and codegen {t['codegen_ms']:.2f} ms of "
          f"{t['launches_total']:.0f} launches; {t['misses']:.0f} kernels compiled "
          f"({t['compile_ms']:.2f} ms), {t['disk']:.0f} loaded from the disk cache.", "",
          "| stage | wall ms | python ms | waits ms | wait calls | device ms | codegen ms | "
          "launches | compiled | from disk |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in list(doc["stages"].items()) + [("**total**", None)]:
        s = s or {**t, "launches": {}}
        kinds = ", ".join(f"{k} {v:.0f}" for k, v in s["launches"].items())
        ls.append(f"| {name} | {s['wall_ms']:.2f} | {s['python_ms']:.2f} | {s['waits_ms']:.2f} "
                  f"| {s['wait_calls']:.0f} | {s['device_ms']:.2f} | {s['codegen_ms']:.2f} | "
                  f"{s['launches_total']:.0f}{f' ({kinds})' if kinds else ''} | "
                  f"{s['misses']:.0f} | {s['disk']:.0f} |")
    ls += ["", "Largest own time under cProfile (share of the profiled frames):", "",
           "| function | calls per frame | share |", "|---|---|---|"]
    ls += [f"| `{r['function']}` | {r['calls_per_frame']:.0f} | {r['share']:.1%} |"
           for r in doc["hot_functions"]]
    return "\n".join(ls) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m validation.profile",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("scene", nargs="?", default="shafts_point",
                    help="scene stem of mitsuba_scenes/ or a path")
    ap.add_argument("--res", type=int, default=16, help="film width in pixels")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--moving", action="store_true",
                    help="each frame from a new camera position (compiling included)")
    ap.add_argument("-o", "--output", help="write OUTPUT.json and OUTPUT.md")
    ap.add_argument("--images", metavar="OUT.npz",
                    help="instead: render the IMAGE_SCENES into OUT.npz (``images``)")
    ap.add_argument("--compare", nargs=2, metavar="NPZ",
                    help="instead: compare two --images files bitwise (exit 1 if any differs)")
    ap.add_argument("--ab-summary", metavar="DIR",
                    help="instead: summarise scripts/fixed_cost_ab.sh's files in DIR")
    add_settings_arguments(ap)
    args = ap.parse_args(argv)
    import epi_scatter  # noqa: F401  (selects LLVM and the variant)
    from validation.bench import _atomic, _write
    if args.compare:
        bad = differing(*args.compare)
        print(f"{len(bad)} images differ" + "".join(f"\n  {k}: {d}" for k, d in bad))
        return 1 if bad else 0
    if args.ab_summary:
        ab_summary(args.ab_summary)
        print(open(os.path.join(args.ab_summary, "summary.md")).read(), end="")
        return 0
    if args.images:
        print(f"{images(args.images)} images written to {args.images}")
        return 0
    try:
        doc = profile(args.scene, args.res, args.repeats, settings_from_args(args), args.moving)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"profile: error: {exc}", file=sys.stderr)
        return 2
    text = markdown(doc)
    print(text, end="")
    if args.output:
        _atomic(args.output + ".json", lambda p: _write(p, json.dumps(doc, indent=1)))
        _atomic(args.output + ".md", lambda p: _write(p, text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
