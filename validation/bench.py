"""Benchmarks. ``python -m validation.bench frame`` times warm renders of one frame;
``python -m validation.bench peers`` puts ours beside the shadow-map ray marcher (time and
in-scatter error against the pixel-centre oracle, measured in the same run).

Every render's stages are synchronised (``dr.eval`` + ``dr.sync_thread``) before their clock
stops (``epi_scatter.pipeline``); the first render compiles the kernels and is not counted;
the figures are medians (and min/max) over ``--repeats`` warm renders, in milliseconds.
"epipolar stages" = everything the algorithm does after scene loading (all stages).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from epi_scatter import Settings, load_scene, render
from epi_scatter.raymarch import render_raymarch
from validation import metrics
from validation.accuracy import oracle_images, provenance, scene_path


def frame(scene: str = "shafts_point", res: int = 512, repeats: int = 10,
          settings: Settings | None = None) -> dict:
    """Median/min/max ms per stage of ``repeats`` warm renders of ``scene`` at ``res``^2."""
    setup = load_scene(scene_path(scene), res=res)
    settings = settings or Settings()
    render(setup, settings)                                  # compile
    runs = [render(setup, settings).timings for _ in range(repeats)]
    stats = {k: {"median": 1e3 * float(np.median([t[k] for t in runs])),
                 "min": 1e3 * float(min(t[k] for t in runs)),
                 "max": 1e3 * float(max(t[k] for t in runs))} for k in runs[0]}
    return {"scene": scene, "resolution": res, "repeats": repeats, "stages_ms": stats,
            "settings": {k: str(v) for k, v in vars(settings).items()}, "provenance": provenance()}


def _median_ms(run, repeats):
    run()                                                    # compile
    times = [run() for _ in range(repeats)]
    return {k: 1e3 * float(np.median([t[k] for t in times])) for k in times[0]}


def peers(scene: str = "shafts_point", res: int = 256, repeats: int = 3,
          steps=(16, 64, 256), shadow_map_size: int = 1024) -> dict:
    """Ours (default settings) and the ray marcher (``steps``, equiangular and uniform): median
    warm ms per stage and in-scatter relMSE / FLIP against the pixel-centre oracle."""
    stem = os.path.splitext(os.path.basename(scene_path(scene)))[0]
    setup = load_scene(scene_path(scene), res=res)
    _, ref, source = oracle_images(setup, stem)
    rows = []

    def row(method, knob, ms, ins):
        rows.append({"method": method, "knob": knob, "ms": ms,
                     "relmse": float(metrics.compute("relmse", ref, ins)),
                     "flip": float(metrics.compute("flip", ref, ins))})

    row("epipolar", "default", _median_ms(lambda: render(setup).timings, repeats),
        render(setup).inscatter)
    for placement in ("equiangular", "uniform"):
        for n in steps:
            run = lambda: render_raymarch(setup, n, shadow_map_size, placement)  # noqa: E731
            row(f"raymarch {placement}", f"{n} steps", _median_ms(lambda: run()[2], repeats),
                run()[1])
    return {"scene": stem, "resolution": res, "reference": source, "repeats": repeats,
            "shadow_map_size": shadow_map_size, "rows": rows, "provenance": provenance()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m validation.bench", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("frame", help="warm stage times of one frame")
    p.add_argument("--scene", default="shafts_point")
    p.add_argument("--res", type=int, default=512)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("-o", "--output", help="also write the result as JSON here")
    p = sub.add_parser("peers", help="ours beside the ray marcher: time and error")
    p.add_argument("--scene", default="shafts_point")
    p.add_argument("--res", type=int, default=256)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("-o", "--output", help="also write the result as JSON here")
    args = ap.parse_args(argv)
    if args.command == "frame":
        out = frame(args.scene, args.res, args.repeats)
        for k, v in out["stages_ms"].items():
            print(f"{k:12s} median {v['median']:8.1f} ms   (min {v['min']:.1f}, max {v['max']:.1f})")
    else:
        out = peers(args.scene, args.res, args.repeats)
        print(f"{out['scene']} {args.res}^2, in-scatter vs {out['reference']}")
        for r in out["rows"]:
            stages = ", ".join(f"{k} {v:.1f}" for k, v in r["ms"].items() if k != "total")
            print(f"{r['method']:22s} {r['knob']:10s} total {r['ms']['total']:7.1f} ms  "
                  f"relMSE {r['relmse']:.2e}  FLIP {r['flip']:.4f}   ({stages})")
    if args.output:
        os.makedirs(os.path.dirname(os.path.abspath(args.output)), exist_ok=True)
        with open(args.output, "w") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
