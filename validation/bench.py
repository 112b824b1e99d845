"""Benchmarks. ``python -m validation.bench frame`` times warm renders of one frame.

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
from validation.accuracy import provenance, scene_path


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m validation.bench", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("frame", help="warm stage times of one frame")
    p.add_argument("--scene", default="shafts_point")
    p.add_argument("--res", type=int, default=512)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("-o", "--output", help="also write the result as JSON here")
    args = ap.parse_args(argv)
    out = frame(args.scene, args.res, args.repeats)
    for k, v in out["stages_ms"].items():
        print(f"{k:12s} median {v['median']:8.1f} ms   (min {v['min']:.1f}, max {v['max']:.1f})")
    if args.output:
        os.makedirs(os.path.dirname(os.path.abspath(args.output)), exist_ok=True)
        with open(args.output, "w") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
