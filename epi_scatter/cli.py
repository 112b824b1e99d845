"""Command line: ``epi-scatter render | demo | accuracy | report | stress | reference | bench | skips``."""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys

DEFAULT_SCENE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                             "mitsuba_scenes", "shafts_point.xml")


def _boolean(text: str) -> bool:
    """true/false, yes/no, on/off or 1/0 (argparse's bool() would take "false" as True)."""
    value = {"true": True, "yes": True, "on": True, "1": True,
             "false": False, "no": False, "off": False, "0": False}.get(text.lower())
    if value is None:
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return value


def add_settings_arguments(p: argparse.ArgumentParser) -> None:
    """One ``--flag`` per field of ``Settings`` (read back by ``settings_from_args``)."""
    from .pipeline import Settings
    g = p.add_argument_group("algorithm settings (defaults: epi_scatter.Settings)")
    for f in dataclasses.fields(Settings):
        flag = "--" + f.name.replace("_", "-")
        if isinstance(f.default, tuple):
            g.add_argument(flag, metavar="KxK", help=f"default {'x'.join(map(str, f.default))}")
        elif isinstance(f.default, bool):
            g.add_argument(flag, type=_boolean, metavar="BOOL", help=f"default {f.default}")
        else:
            kind = int if f.default is None else type(f.default)
            g.add_argument(flag, type=kind, metavar=kind.__name__.upper(),
                           help=f"default {f.default}")


def settings_from_args(args):
    from .pipeline import Settings
    kw = {}
    for f in dataclasses.fields(Settings):
        v = getattr(args, f.name)
        if v is None:
            continue
        if isinstance(f.default, tuple):
            try:
                v = tuple(int(x) for x in v.lower().split("x"))
            except ValueError:
                raise ValueError(f"--{f.name.replace('_', '-')} {v!r}: expected e.g. 64x64") from None
        kw[f.name] = v
    return Settings(**kw)


def _load(args):
    from .scene import load_scene
    return load_scene(args.scene, **({"res": args.res} if args.res else {}))


def cmd_render(args) -> int:
    from .dump import dump_stages
    from .exr import write_exr
    from .pipeline import render
    settings = settings_from_args(args)
    if not args.output.lower().endswith(".exr"):
        raise ValueError(f"-o {args.output}: the output must be an .exr file")
    result = render(_load(args), settings)
    write_exr(args.output, result.image)
    if args.inscatter:
        write_exr(args.inscatter, result.inscatter)
    print(f"wrote {args.output}")
    if args.dump_stages:
        files = dump_stages(result, args.dump_stages, args.dot_slice)
        print(f"wrote {len(files)} stage files to {args.dump_stages}")
    _print_timings(result)
    return 0


def _print_timings(result) -> None:
    print("time per stage (ms): " + ", ".join(f"{k} {v * 1e3:.1f}" for k, v in result.timings.items()))
    for k, why in result.skipped.items():
        print(f"skipped {k}: {why}")
    for k, what in result.warnings.items():
        print(f"warning, {k}: {what}", file=sys.stderr)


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
    return 1 if doc["summary"]["failed"] else 0


def cmd_accuracy(args) -> int:
    from validation.accuracy import accuracy_table
    if args.res is not None and args.res < 1:
        raise ValueError(f"--res {args.res}: must be >= 1 pixel")
    rows = accuracy_table(args.scenes, settings_from_args(args), args.output, args.res)
    failed = [r["scene"] for r in rows if not r["pass"]]
    print(f"wrote {args.output}.md and .json; {len(rows) - len(failed)}/{len(rows)} scenes within "
          "their thresholds" + (f"; over: {', '.join(failed)}" if failed else ""))
    return 0


def cmd_stress(args) -> int:
    from validation.stress import run, write_summary
    if args.cases < 1:
        raise ValueError(f"--cases {args.cases}: must be >= 1")
    summary = run(args.cases, args.seed, progress=True, steps=args.steps)
    cmd = f"epi-scatter stress --cases {args.cases} --seed {args.seed} --steps {args.steps} -o {args.output}"
    files = write_summary(summary, args.output, cmd)
    print(f"wrote {', '.join(files)}; {summary['failed']}/{summary['cases']} cases failed "
          f"({summary['known_failures']} known)")
    return 0


FORWARD = {"reference": ("validation.ground_truth", "volpath ground truth"),
           "bench": ("validation.bench", "time against error of ours and the peers"),
           "skips": ("validation.skips", "what the skips save, per scene and for a camera sequence")}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in FORWARD:                  # its own parser, --help included
        import importlib
        import epi_scatter  # noqa: F401  (LLVM selection)
        return importlib.import_module(FORWARD[argv[0]][0]).main(argv[1:])
    ap = argparse.ArgumentParser(prog="epi-scatter", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("render", help="render a scene with the epipolar algorithm")
    p.add_argument("scene", help="Mitsuba XML scene file")
    p.add_argument("-o", "--output", required=True, help="output EXR (full image)")
    p.add_argument("--inscatter", help="also write the in-scatter-only EXR here")
    p.add_argument("--res", type=int, help="override the scene's $res default")
    p.add_argument("--dump-stages", metavar="DIR", help="write every stage into DIR")
    p.add_argument("--dot-slice", type=int, help="slice whose min-max tree goes to .dot")
    add_settings_arguments(p)
    p.set_defaults(func=cmd_render)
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
    p = sub.add_parser("stress", help="random stress cases, checked; summary JSON + MD")
    p.add_argument("--cases", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=1024, help="oracle quadrature steps")
    p.add_argument("-o", "--output", default="reports/stress_summary", help="path without extension")
    p.set_defaults(func=cmd_stress)
    for name, (module, what) in FORWARD.items():       # listed here, run by main directly
        sub.add_parser(name, help=f"{what} (python -m {module})", add_help=False)
    args = ap.parse_args(argv)
    try:
        import epi_scatter  # noqa: F401  (LLVM selection; its error is reported below)
        return args.func(args)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"epi-scatter {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
