"""How much of ours' cheapest sun frame could any cut of the edge correction buy? (Issue
17's sweep: sun_behind at in-scatter relMSE 1e-3.)

Times, in one process and in turns (``validation.bench.measure``, the sweep's own timing),
ours at the given settings as it is, and ours with ``radiance.correct_edges`` at no cost (it
returns 0: the leaves where the two slices disagree keep the blend), beside the directional
ray marcher at 32 and 64 steps. The ablated image is wrong (its error is printed too), its
time is a floor: no faster edge correction can make the frame cheaper than that.

    PYTHONPATH=. .venv/bin/python scripts/sun_ablation.py --rounds 3 > reports/sun_ablation.md
"""
import argparse
import json
import os
import statistics

import epi_scatter  # noqa: F401  (LLVM first)
import drjit as dr
import mitsuba as mi
from epi_scatter import sun_pass
from validation.bench import measure, references

OURS = "epipolar"
PEERS = [("raymarch uniform", {"steps": 32, "shadow_map_size": 512}),
         ("raymarch uniform", {"steps": 64, "shadow_map_size": 1024})]


def _no_edges(rect, picks, run_start, run_length, beta, *args):
    """``correct_edges`` at no cost: no change to the walk's sums."""
    return [dr.zeros(mi.Float, dr.width(beta)) for _ in range(args[-1])]


def ablated(parts: tuple):
    """Context: ``parts`` of ours ("edges") cost nothing while inside."""
    class Ablation:
        def __enter__(self):
            self.saved = sun_pass.correct_edges
            if "edges" in parts:
                sun_pass.correct_edges = _no_edges

        def __exit__(self, *exc):
            sun_pass.correct_edges = self.saved
    return Ablation()


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="sun_behind")
    p.add_argument("--res", type=int, default=256)
    p.add_argument("--settings", default='{"slice_spacing": 4.0, "gamma_samples": 64}')
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--repeats", type=int, default=9)
    p.add_argument("--cache", default="out/sun_ablation")
    a = p.parse_args()
    os.makedirs(a.cache, exist_ok=True)
    refs = references(a.scene, a.res, a.cache)
    settings = json.loads(a.settings)
    rows = [(f"ours {a.settings}", OURS, settings, ()),
            ("ours, edges at no cost", OURS, settings, ("edges",))]
    rows += [(f"{m} {p_['steps']} steps, map {p_['shadow_map_size']}", m, p_, ())
             for m, p_ in PEERS]
    times = {r[0]: [] for r in rows}
    errors = {}
    for _ in range(a.rounds):
        for label, method, params, parts in rows:
            with ablated(parts):
                r = measure(dict(scene=a.scene, res=a.res, method=method, params=params,
                                 repeats=a.repeats, references=refs))
            times[label].append(r["time_ms"]["inscatter"])
            errors[label] = r["errors"]["inscatter"]["relmse"]
    print(f"# What the sun's edge correction could buy ({a.scene}, "
          f"{a.res}^2)\n")
    print(f"`PYTHONPATH=. python scripts/sun_ablation.py --scene {a.scene} --res {a.res} "
          f"--settings '{a.settings}' --rounds {a.rounds} --repeats {a.repeats}` (its docstring "
          "says what is taken out; the ablated image is wrong, its time a floor). "
          "Median of the rounds' medians, the rows in turns in one process.\n")
    print("| method | frame ms (median of rounds) | rounds | in-scatter relMSE |")
    print("|---|---|---|---|")
    for label, *_ in rows:
        t = times[label]
        print(f"| {label} | {statistics.median(t):.1f} | {', '.join(f'{v:.1f}' for v in t)} | "
              f"{errors[label]:.2e} |")


if __name__ == "__main__":
    main()
