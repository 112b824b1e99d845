"""Command line of the renderer: ``python -m epi_scatter.cli render``; ``epi-scatter``
(``validation.cli``) extends its parser with the validation commands."""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys


def _boolean(text: str) -> bool:
    """true/false, yes/no, on/off or 1/0 (argparse's bool() would take "false" as True)."""
    value = {"true": True, "yes": True, "on": True, "1": True,
             "false": False, "no": False, "off": False, "0": False}.get(text.lower())
    if value is None:
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return value


def add_settings_arguments(p: argparse.ArgumentParser) -> None:
    """``--preset`` and one ``--flag`` per field of ``Settings`` (read back by
    ``settings_from_args``)."""
    from .pipeline import PRESET_LEVELS, Settings
    g = p.add_argument_group("algorithm settings (defaults: epi_scatter.Settings)")
    g.add_argument("--preset", choices=list(PRESET_LEVELS), help="start from a preset, which "
                   "the flags below override: " + ", ".join(
                       f"{k} (in-scatter relMSE <= {v:g} on the bench scenes)"
                       for k, v in PRESET_LEVELS.items()))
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


def settings_from_args(args, base=None):
    """``base`` (default: the defaults) with the fields of ``--preset`` (if given), then those
    given on the command line, replaced."""
    from .integrator import kernel_grid
    from .pipeline import Settings
    if args.preset is not None:
        base = Settings.preset(args.preset, base)
    kw = {}
    for f in dataclasses.fields(Settings):
        v = getattr(args, f.name)
        if v is not None:
            kw[f.name] = kernel_grid(v) if isinstance(f.default, tuple) else v
    return dataclasses.replace(base or Settings(), **kw)


def check_output(flag: str, path: str, folder: bool = False) -> None:
    """Refuse, before any work, an output ``path`` (a file, or a ``folder``) that cannot be
    written: an existing one of the other kind, a parent that is a file, or a parent folder
    (the nearest existing one: the rest is created) that is not writable."""
    full = os.path.abspath(path)
    if os.path.exists(full) and os.path.isdir(full) != folder:
        raise ValueError(f"{flag} {path}: is {'a file' if folder else 'a folder'}; expected "
                         f"{'a folder' if folder else 'a file'}")
    parent = os.path.dirname(full)
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise ValueError(f"{flag} {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: the folder {parent} is not writable")


IMAGE_FORMATS = (".exr", ".png")
STRICT_EXIT = 3   # render --strict: the result carries warnings


def write_image(path: str, image, exposure: float = 0.0) -> None:
    """``image`` (linear HxWx3) to ``path``: .exr linear (``exr.write_exr``), .png 8-bit sRGB
    at ``exposure`` stops (``tonemap.srgb8``)."""
    from .exr import write_exr
    from .tonemap import png_bytes
    if path.lower().endswith(".png"):
        data = png_bytes(image, exposure)
        with open(path, "wb") as f:
            f.write(data)
    else:
        write_exr(path, image)


def cmd_render(args) -> int:
    """Render with the settings of the scene's epipolar integrator (if any), which the
    command line's flags override."""
    from .dump import dump_stages
    from .integrator import settings_in
    from .pipeline import render
    from .scene import load_scene
    for flag, path in (("-o", args.output), ("--inscatter", args.inscatter)):
        if path and not path.lower().endswith(IMAGE_FORMATS):
            raise ValueError(f"{flag} {path}: the output must be an .exr file (linear) or a "
                             ".png file (sRGB, --exposure)")
    if not math.isfinite(args.exposure):
        raise ValueError(f"--exposure {args.exposure}: must be a finite number of stops")
    if args.exposure and not any(p and p.lower().endswith(".png")
                                 for p in (args.output, args.inscatter)):
        raise ValueError(f"--exposure {args.exposure}: applies to .png outputs only (an .exr "
                         "stays linear)")
    if args.res is not None and args.res < 1:
        raise ValueError(f"--res {args.res}: must be >= 1 pixel")
    for flag, path, folder in (("-o", args.output, False), ("--inscatter", args.inscatter, False),
                               ("--dump-stages", args.dump_stages, True)):
        if path:
            check_output(flag, path, folder)
    setup = load_scene(args.scene, args.unsupported_emitters,
                       **({"res": args.res} if args.res is not None else {}))
    settings = settings_from_args(args, settings_in(setup.scene))
    result = render(setup, settings)
    for path, image in ((args.output, result.image), (args.inscatter, result.inscatter)):
        if path:
            write_image(path, image, args.exposure)
    print(f"wrote {args.output}")
    if args.dump_stages:
        files = dump_stages(result, args.dump_stages, args.dot_slice)
        print(f"wrote {len(files)} stage files to {args.dump_stages}")
    _print_timings(result)
    return STRICT_EXIT if args.strict and result.warnings else 0


def _print_timings(result) -> None:
    print("time per stage (ms): " + ", ".join(f"{k} {v * 1e3:.1f}" for k, v in result.timings.items()))
    for k, why in result.skipped.items():
        print(f"skipped {k}: {why}")
    for k, what in result.warnings.items():
        print(f"warning, {k}: {what}", file=sys.stderr)


def parser(prog: str = "python -m epi_scatter.cli", description: str = __doc__):
    """The argument parser with the ``render`` command, and its subcommand table to extend
    (``add_parser``; a command sets ``func``, which ``run`` calls with the parsed arguments)."""
    ap = argparse.ArgumentParser(prog=prog, description=description)
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("render", help="render a scene with the epipolar algorithm")
    p.add_argument("scene", help="Mitsuba XML scene file")
    p.add_argument("-o", "--output", required=True,
                   help="output image: .exr (linear) or .png (8-bit sRGB, as mi.util.write_bitmap)")
    p.add_argument("--inscatter", help="also write the in-scatter alone here (.exr or .png)")
    p.add_argument("--exposure", type=float, default=0.0, metavar="STOPS",
                   help="PNG outputs: scale by 2^STOPS before the sRGB curve (default 0)")
    p.add_argument("--res", type=int, help="the scene's $res; a film without $res becomes "
                   "RES pixels wide, its height in proportion")
    p.add_argument("--dump-stages", metavar="DIR", help="write every stage into DIR")
    p.add_argument("--dot-slice", type=int, help="slice whose min-max tree goes to .dot")
    p.add_argument("--strict", action="store_true",
                   help=f"exit {STRICT_EXIT} when the render warns that it may be outside the "
                        "validated accuracy (the image is still written)")
    add_settings_arguments(p)
    p.set_defaults(func=cmd_render)
    return ap, sub


def run(ap: argparse.ArgumentParser, argv=None) -> int:
    """Parse ``argv`` and run its command; bad input: a clear message and exit code 2."""
    args = ap.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"{ap.prog} {args.command}: error: {exc}", file=sys.stderr)
        return 2


def main(argv=None) -> int:
    return run(parser()[0], argv)


if __name__ == "__main__":
    sys.exit(main())
