"""What the skips save (issue 7): per scene, the warm frame time with every skip (the default)
and with ``Settings(skips=False)``, and the in-scatter error of both against the pixel-centre
oracle; plus a 10-frame sequence (camera moving, light and geometry static, ``resample`` mode)
rendered with a shared ``FrameCache`` against the same frames without skips.

    python -m validation.skips -o reports/skips        # writes skips.json and skips.md

Times are medians over ``repeats`` warm renders (the first render compiles the kernels and is
not counted; every stage is synchronised before its clock stops), in milliseconds; "saving" is
the ratio of the medians, measured in the same run.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys

import numpy as np
from tqdm import tqdm

from epi_scatter import FrameCache, Settings, load_scene, mi, render
from validation import metrics
from validation.accuracy import SCENE_DIR, oracle_images, provenance, scene_path

SEQUENCE_FRAMES = 10


def _frame_ms(result) -> float:
    return 1e3 * sum(v for k, v in result.timings.items() if k != "total")


def _interleaved(runs: dict, repeats: int) -> dict:
    """Median ms of each ``runs[name]()`` (a list of Results: one frame or a sequence), run in
    turns so that the machine's load falls on every variant alike; the first turn compiles."""
    times = {name: [] for name in runs}
    for rep in range(repeats + 1):
        for name, run in runs.items():
            frames = run()
            if rep:
                times[name].append(float(np.mean([_frame_ms(r) for r in frames])))
    return {name: float(np.median(t)) for name, t in times.items()}


def scene_row(stem: str, res: int, repeats: int) -> dict:
    """Median ms with and without skips, their in-scatter relMSE / FLIP, and what was skipped."""
    setup = load_scene(scene_path(stem), res=res)
    _, ref, source = oracle_images(setup, stem)
    variants = {"skips": Settings(), "no_skips": Settings(skips=False)}
    ms = _interleaved({k: (lambda s=s: [render(setup, s)]) for k, s in variants.items()}, repeats)
    row = {"scene": stem, "reference": source}
    for name, settings in variants.items():
        result = render(setup, settings)
        row[name] = {"ms": ms[name],
                     "relmse": float(metrics.compute("relmse", ref, result.inscatter)),
                     "flip": float(metrics.compute("flip", ref, result.inscatter))}
        if name == "skips":
            row["skipped"] = {k: v for k, v in result.skipped.items() if k != "shadow_map"
                              or "reused" in v}
    row["saving"] = row["no_skips"]["ms"] / row["skips"]["ms"]
    return row


def _orbit(scene: mi.Scene, key: str, frame: int, origin, target, up):
    """Move the sensor to ``frame`` of a 10-degree orbit of ``origin`` around ``target``."""
    angle = math.radians(10.0 * frame / (SEQUENCE_FRAMES - 1) - 5.0)
    o = np.asarray(origin, float) - target
    c, s = math.cos(angle), math.sin(angle)
    o = np.array([c * o[0] + s * o[2], o[1], -s * o[0] + c * o[2]]) + target
    params = mi.traverse(scene)
    params[key] = mi.ScalarTransform4f().look_at(origin=o.tolist(), target=list(target), up=up)
    params.update()
    return load_scene(scene)


def orbiter(setup):
    """``move(frame)``: ``setup``'s scene with its sensor at ``frame`` (a float is fine) of the
    orbit of ``_orbit``, as a fresh SceneSetup."""
    key = next(k for k in mi.traverse(setup.scene).keys() if k.endswith(".to_world")
               and k.split(".")[0] == setup.scene.sensors()[0].id())
    T = np.array(setup.camera.to_world)
    origin, target = T[:3, 3], T[:3, 3] + T[:3, 2]
    up = T[:3, 1].tolist()
    return lambda frame: _orbit(setup.scene, key, frame, origin, target, up)


def sequence(stem: str, res: int, repeats: int, shadow_map_size: int = 1024) -> dict:
    """Median per-frame ms of a camera orbit with a shared FrameCache (resample mode) and of the
    same frames without skips; the largest per-frame image difference between the two. Both
    integrate every ray (``sample_spacing=0``): the sequence measures the cache."""
    settings = Settings(rectification="resample", shadow_map_size=shadow_map_size,
                        sample_spacing=0)
    move = orbiter(load_scene(scene_path(stem), res=res))
    images = {}

    def run(name, settings):        # render() ignores the cache when settings.skips is False
        cache = FrameCache()
        frames = [render(move(f), settings, cache)
                  for f in range(SEQUENCE_FRAMES)]        # one Mitsuba scene, its sensor moved
        images[name] = [r.image for r in frames]
        return frames

    plain = dataclasses.replace(settings, skips=False)
    timing = _interleaved({"cached": lambda: run("cached", settings),
                           "no_skips": lambda: run("no_skips", plain)}, repeats)
    diff = max(float(np.abs(a - b).max() / max(b.max(), 1e-30))
               for a, b in zip(images["cached"], images["no_skips"]))
    return {"scene": stem, "frames": SEQUENCE_FRAMES, "rectification": "resample",
            "shadow_map_size": shadow_map_size,
            "ms_per_frame": timing, "saving": timing["no_skips"] / timing["cached"],
            "max_image_difference_of_max": diff}


def markdown(out: dict) -> str:
    lines = [f"# What the skips save ({out['resolution']}x{out['resolution']}, median of "
             f"{out['repeats']} warm renders, one run)", "",
             "| scene | ms, skips | ms, no skips | saving | relMSE skips | relMSE no skips | "
             "FLIP skips | FLIP no skips | skipped |", "|---|---|---|---|---|---|---|---|---|"]
    for r in out["scenes"]:
        a, b = r["skips"], r["no_skips"]
        lines.append(f"| {r['scene']} | {a['ms']:.1f} | {b['ms']:.1f} | {r['saving']:.2f}x | "
                     f"{a['relmse']:.2e} | {b['relmse']:.2e} | {a['flip']:.4f} | {b['flip']:.4f} | "
                     + "; ".join(f"{k}: {v}" for k, v in r["skipped"].items()) + " |")
    q = out["sequence"]
    lines += ["", f"## Camera moving, light static: {q['frames']} frames of {q['scene']}, "
              f"rectification={q['rectification']}, {q['shadow_map_size']}² shadow map", "",
              f"- per frame, shared FrameCache: {q['ms_per_frame']['cached']:.1f} ms; without "
              f"skips: {q['ms_per_frame']['no_skips']:.1f} ms; saving {q['saving']:.2f}x",
              f"- largest image difference between the two, per frame, relative to the frame's "
              f"maximum: {q['max_image_difference_of_max']:.2e}", "",
              f"Command: `python -m validation.skips -o reports/skips --res {out['resolution']} "
              f"--repeats {out['repeats']}`; commit {out['provenance'].get('commit')}.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m validation.skips", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="*", help="scene stems (default: all)")
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sequence-scene", default="shafts_point")
    ap.add_argument("-o", "--output", default="reports/skips", help="path without extension")
    args = ap.parse_args(argv)
    stems = args.scenes or sorted(f[:-4] for f in os.listdir(SCENE_DIR) if f.endswith(".xml"))
    rows = [scene_row(s, args.res, args.repeats) for s in tqdm(stems, unit="scene")]
    out = {"resolution": args.res, "repeats": args.repeats, "scenes": rows,
           "sequence": sequence(args.sequence_scene, args.res, args.repeats),
           "provenance": provenance()}
    os.makedirs(os.path.dirname(os.path.abspath(args.output)), exist_ok=True)
    for ext, text in ((".json", json.dumps(out, indent=2)), (".md", markdown(out))):
        tmp = args.output + ext + ".tmp"
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, args.output + ext)
    print(markdown(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
