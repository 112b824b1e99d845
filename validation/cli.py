"""Command line: ``epi-scatter render | demo | accuracy | report | stress | reference | bench | skips``."""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from epi_scatter.cli import add_settings_arguments, parser, run, settings_from_args

DEFAULT_SCENE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                             "mitsuba_scenes", "shafts_point.xml")


def cmd_demo(args) -> int:
    from validation.accuracy import compare_scene
    row = compare_scene(args.scene, settings_from_args(args), out_dir=args.out, res=args.res)
    print(f"scene {row['scene']} ({row['resolution']}), reference: {row['reference']}")
    for term in ("inscatter", "full"):
        print(f"  {term:9s} " + "  ".join(f"{k} {v:.3g}" for k, v in row[term].items()))
    th = row["thresholds"]
    print(f"  within the scene's thresholds (relmse <= {th['relmse']:g}, flip <= {th['flip']:g}): "
          + ("yes" if row["pass"] else "NO"))
    print("warm time per stage (ms, median): "
          + ", ".join(f"{k} {v:.1f}" for k, v in row["timings_ms"].items()))
    print(f"wrote {args.out}")
    from validation.report import generate
    folder = os.path.join(args.out, "report")
    doc = generate([args.scene], folder, settings_from_args(args), args.res, compute_missing=True,
                   command="epi-scatter demo (report)")
    print(f"report: {os.path.join(folder, 'index.html')}")
    return 1 if doc["summary"]["failed"] or not row["pass"] else 0   # 1: missed or failed


def cmd_accuracy(args) -> int:
    from validation.accuracy import accuracy_table
    if args.res is not None and args.res < 1:
        raise ValueError(f"--res {args.res}: must be >= 1 pixel")
    rows = accuracy_table(args.scenes, settings_from_args(args), args.output, args.res)
    failed = [r["scene"] for r in rows if not r["pass"]]
    print(f"wrote {args.output}.md and .json; {len(rows) - len(failed)}/{len(rows)} scenes within "
          "their thresholds" + (f"; over: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


def cmd_stress(args) -> int:
    from validation import stress
    if args.cases < 1:
        raise ValueError(f"--cases {args.cases}: must be >= 1")
    args.output = args.output or ("reports/stress_summary" if args.family == "point"
                                  else f"reports/stress_{args.family}")
    from validation.cluster import connect
    with connect(args.cluster) as cluster:
        summary = stress.run(args.cases, args.seed, progress=True, steps=args.steps,
                             family=args.family, cluster=cluster)
    cmd = (f"epi-scatter stress --family {args.family} --cases {args.cases} --seed {args.seed} "
           f"--steps {args.steps} -o {args.output}")
    files = stress.write_summary(summary, args.output, cmd)
    print(f"wrote {', '.join(files)}; {summary['failed']}/{summary['cases']} cases failed "
          f"({summary['known_failures']} known); {sum(summary['refused'].values())} refused "
          "by design")
    return 0


FORWARD = {"reference": ("validation.ground_truth", "volpath ground truth"),
           "bench": ("validation.bench", "time against error of ours and the peers"),
           "skips": ("validation.skips", "what the skips save, per scene and for a camera sequence")}


def main(argv=None) -> int:
    """``epi-scatter``: the renderer's parser (``epi_scatter.cli.parser``) and the validation
    commands; ``FORWARD``'s commands get their arguments untouched."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in FORWARD:                  # its own parser, --help included
        return importlib.import_module(FORWARD[argv[0]][0]).main(argv[1:])
    ap, sub = parser("epi-scatter", __doc__)
    p = sub.add_parser("demo", help="render a scene and print its error against the oracle")
    p.add_argument("scene", nargs="?", default=DEFAULT_SCENE)
    p.add_argument("--res", type=int)
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    add_settings_arguments(p)
    p.set_defaults(func=cmd_demo)
    p = sub.add_parser("accuracy", help="metrics and stage times of every scene vs the oracle")
    p.add_argument("--scenes", nargs="*", help="scene stems (default: all)")
    p.add_argument("--res", type=int, help="render at RES x RES (default: each scene's own; "
                   "the oracle is rendered where no committed reference has that size)")
    p.add_argument("-o", "--output", default="reports/accuracy", help="path without extension")
    add_settings_arguments(p)
    p.set_defaults(func=cmd_accuracy)
    from validation import report
    p = sub.add_parser("report", help="static HTML accuracy report of every scene",
                       description=report.__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    report.add_arguments(p)
    p.set_defaults(func=lambda a: report.run(
        a, "epi-scatter " + " ".join(argv)))
    from validation import stress
    p = sub.add_parser("stress", help="random stress cases, checked; summary JSON + MD")
    p.add_argument("--cases", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=1024,
                   help="oracle quadrature steps to start from (doubled until the reference "
                   "converges: stress.converged_reference)")
    p.add_argument("--family", choices=list(stress.FAMILIES), default="point",
                   help="point: one point light in fog filling the scene (validation.stress."
                        "case_from_unit); lamps: 1..3 point, spot, textured and projector lights, "
                        "fog filling the scene or inside a null cube or sphere "
                        "(lamp_case_from_unit); sun: a directional light in a fog volume "
                        "(sun_case_from_unit); defaults: the point family's scenes at "
                        "Settings() defaults, bound the README's 2e-4; blended: the same with "
                        "resolve_edges=False")
    p.add_argument("-o", "--output", help="path without extension (default "
                   "reports/stress_summary; other families: reports/stress_FAMILY)")
    from validation.cluster import HELP as CLUSTER_HELP
    p.add_argument("--cluster", help=CLUSTER_HELP + " (one task per case)")
    p.set_defaults(func=cmd_stress)
    for name, (module, what) in FORWARD.items():       # listed here, run by main directly
        sub.add_parser(name, help=f"{what} (python -m {module})", add_help=False)
    return run(ap, argv)


if __name__ == "__main__":
    sys.exit(main())
