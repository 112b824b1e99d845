"""The scene from outside the project (``cbox_fog.xml``, Mitsuba's Cornell box) rendered the
Mitsuba way and checked against the oracle.

``python mitsuba_scenes/external/check.py [--res 256] [--spp 0] [-o FILE.json]``: the file
with its integrator line switched to ``<integrator type="epipolar">`` (AOV ``ins``: the
in-scatter), rendered by ``mi.render``, against the pixel-centre oracle
(``validation.oracle``) of the file as it is: relMSE and HDR-FLIP of the image and of the
in-scatter (thresholds relMSE <= 2e-4, FLIP <= 0.02), and whether ``mi.render``'s image is
``epi_scatter.render``'s bitwise. ``--spp N``: also the file's own volpath (max_depth 2) at N
spp in ``CHUNKS`` seeds, the per-pixel Z-test pass rate (z = 3) and bias (%) of our image
against it. Exit 1 when a threshold is missed.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))

import epi_scatter  # noqa: E402  (selects LLVM before Mitsuba is imported)
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

from epi_scatter.integrator import difference  # noqa: E402
from validation import metrics, oracle  # noqa: E402

SCENE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "cbox_fog.xml")
VOLPATH = re.compile(r"<integrator type=\"volpath\">.*?</integrator>", re.S)
OURS = '<integrator type="epipolar"><string name="aovs" value="ins:inscatter"/></integrator>'
THRESHOLDS = {"relmse": 2e-4, "flip": 0.02}
CHUNKS = 8


def load_switched(path: str, integrator: str, **params) -> mi.Scene:
    """``mi.load_file`` of the scene file ``path`` with its volpath integrator element
    replaced by ``integrator`` (written next to it, so that relative paths resolve, and
    removed once loaded)."""
    with open(path) as f:
        text = f.read()
    if len(VOLPATH.findall(text)) != 1:
        raise ValueError(f"{path}: expected one <integrator type=\"volpath\"> element")
    fd, copy = tempfile.mkstemp(suffix=".xml", dir=os.path.dirname(os.path.abspath(path)))
    try:
        with os.fdopen(fd, "w") as f:
            f.write(VOLPATH.sub(integrator, text))
        return mi.load_file(copy, **{k: str(v) for k, v in params.items()})
    finally:
        os.remove(copy)


def check(path: str = SCENE, res: int = 256, spp: int = 0) -> dict:
    """The figures of the module docstring (``pass``: every threshold met)."""
    scene = load_switched(path, OURS, res=res)
    tensor = np.asarray(mi.render(scene))
    names = [c.name for c in scene.sensors()[0].film().bitmap().struct_()]
    image, inscatter = (tensor[..., [names.index(c) for c in cs]] for cs in
                        (("R", "G", "B"), ("ins.R", "ins.G", "ins.B")))
    direct = epi_scatter.render(epi_scatter.load_scene(path, res=res)).image
    ref = oracle.render_oracle(oracle.load_setup(path, res=res))
    volpath = mi.load_file(path, res=str(res))
    row = {"scene": os.path.basename(path), "resolution": f"{image.shape[1]}x{image.shape[0]}",
           "integrator_in_file": volpath.integrator().class_name(),
           "integrator_warning": difference(volpath.integrator()),
           "mi_render_equals_render": bool(np.array_equal(image, direct)),
           "thresholds": THRESHOLDS}
    for term, ours, truth in (("full", image, ref.full), ("inscatter", inscatter, ref.inscatter)):
        row[term] = {m: float(metrics.compute(m, truth, ours)) for m in THRESHOLDS}
    if spp:
        chunks = np.stack([np.asarray(mi.render(volpath, spp=spp // CHUNKS, seed=s))
                           for s in range(CHUNKS)])
        mean, var = chunks.mean(axis=0), chunks.var(axis=0, ddof=1) / CHUNKS
        row["volpath"] = {"spp": spp // CHUNKS * CHUNKS, "ztest_pass_rate": float(
            metrics.compute("ztest_pass_rate", mean, image, reference_variance=var)),
            "bias_percent": float(metrics.compute("bias_percent", mean, image))}
    row["pass"] = row["mi_render_equals_render"] and all(
        row[t][m] <= lim for t in ("full", "inscatter") for m, lim in THRESHOLDS.items())
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python mitsuba_scenes/external/check.py",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--spp", type=int, default=0, help="also volpath at this many spp")
    ap.add_argument("-o", "--output", help="write the figures to this JSON file")
    args = ap.parse_args(argv)
    row = check(res=args.res, spp=args.spp)
    print(json.dumps(row, indent=2))
    if args.output:
        with open(args.output, "w") as f:
            json.dump(row, f, indent=2)
    return 0 if row["pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
