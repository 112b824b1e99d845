"""Accuracy of the epipolar renderer against the pixel-centre oracle, per scene.

``compare_scene`` renders one scene (warm: the first render compiles the kernels and is not
timed; the reported stage times are medians of ``repeats`` warm renders), compares in-scatter
and full image with the committed oracle (``validation/references/<stem>/``; computed on the
fly when missing or of another resolution) and checks the scene's thresholds (metadata
``thresholds.relmse`` and ``thresholds.flip_mean``, on both terms). Pixel-centre renders
(``subpixels = 1``) are compared with the pixel-centre oracle, so that antialiasing is not mixed
into the algorithm's error; supersampled ones with the antialiased oracle and, by a per-pixel
Z-test, with the volpath references.
``accuracy_table`` does it for every scene and writes ``<output>.md`` and ``<output>.json``:

    epi-scatter accuracy -o reports/accuracy
    epi-scatter accuracy --subpixels 4 -o reports/accuracy_aa

``regressions`` says what a row does wrong: a threshold crossed, or a relMSE or FLIP more than
``DRIFT`` above the committed record (``recorded``: ``reports/accuracy.json``), so that the
default test run catches slow drift below the thresholds too (``tests/test_accuracy.py``).
"""
from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
from collections import Counter

import numpy as np

from epi_scatter import Settings, envelope, load_scene, render
from epi_scatter.dump import pass_prefixes
from epi_scatter.exr import read_exr, write_exr
from validation import metrics

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE_DIR = os.path.join(ROOT, "mitsuba_scenes")
REFERENCE_DIR = os.path.join(ROOT, "validation", "references")
METRICS = ("relmse", "flip", "smape", "mape", "rmse", "delta_e_itp", "bias_percent")
ORACLE_STEPS = 1024


def scene_path(scene: str) -> str:
    """A scene file path from a path or a stem of ``mitsuba_scenes/``."""
    if os.path.isfile(scene):
        return scene
    path = os.path.join(SCENE_DIR, scene + ".xml")
    if not os.path.isfile(path):
        known = sorted(f[:-4] for f in os.listdir(SCENE_DIR) if f.endswith(".xml"))
        raise FileNotFoundError(f"scene {scene!r} not found (a file, or one of: {', '.join(known)})")
    return path


def scene_metadata(path: str) -> dict:
    meta = os.path.splitext(path)[0] + ".json"
    if not os.path.isfile(meta):
        return {}
    with open(meta) as f:
        return json.load(f)


def thresholds(meta: dict) -> tuple[dict, str | None]:
    """({metric: largest passing value}, reason) from a scene's metadata ``thresholds``
    (``relmse``, ``flip_mean``; defaults 2e-4 and 0.02, the project's promise)."""
    th = meta.get("thresholds", {})
    return {"relmse": th.get("relmse", 2e-4), "flip": th.get("flip_mean", 0.02)}, th.get("reason")


def oracle_images(setup, stem: str, antialiased: bool = False, compute: bool = True):
    """(full, inscatter, source) of the oracle for ``setup``'s resolution: pixel centres, or
    (``antialiased``) the box-filtered pixel average that volpath also estimates. The committed
    images are used when they exist at this resolution, else the oracle is rendered now
    (``compute``) or FileNotFoundError is raised."""
    kind = "aa" if antialiased else "px"
    base = os.path.join(REFERENCE_DIR, stem, f"{stem}_oracle_{kind}_")
    shape = (setup.camera.height, setup.camera.width)
    if os.path.isfile(base + "full.exr") and os.path.isfile(base + "inscatter.exr"):
        full, ins = read_exr(base + "full.exr"), read_exr(base + "inscatter.exr")
        if full.shape[:2] == shape:
            return full, ins, os.path.relpath(base + "*.exr", ROOT)
    if not compute:
        raise FileNotFoundError(f"no committed oracle reference {os.path.relpath(base, ROOT)}"
                                f"{{full,inscatter}}.exr at {shape[1]}x{shape[0]} "
                                "(make references, or compute it now)")
    from validation.oracle import file_setup, render_oracle
    n = 4 if antialiased else 1
    # the scene file itself: the renderer's setup of a bounded fog is a copy without the bound
    o = render_oracle(file_setup(setup), steps=ORACLE_STEPS, subpixels=n, progress=True)
    return o.full, o.inscatter, f"oracle computed now ({ORACLE_STEPS} steps, {n}x{n} rays per pixel)"


def volpath_images(setup, stem: str):
    """{term: (mean, variance)} of the committed volpath references at this resolution."""
    out = {}
    for term in ("full", "inscatter"):
        base = os.path.join(REFERENCE_DIR, stem, f"{stem}_{term}_")
        if os.path.isfile(base + "mean.exr") and os.path.isfile(base + "variance.exr"):
            mean = read_exr(base + "mean.exr")
            if mean.shape[:2] == (setup.camera.height, setup.camera.width):
                out[term] = (mean, read_exr(base + "variance.exr"))
    return out


def envelope_verdict(row: dict) -> str:
    """"within", "warned" (over the promise, with a warning), "**silent**" (over it without
    one) or "false alarm" (a warning, within it) of an accuracy row."""
    over = row["inscatter"]["relmse"] > envelope.TABLE_RELMSE
    if row["warnings"]:
        return "warned" if over else "false alarm"
    return "**silent**" if over else "within"


def compare_scene(scene: str, settings: Settings | None = None, out_dir: str | None = None,
                  res: int | None = None, repeats: int = 3, measures=METRICS) -> dict:
    """Metrics (``measures``, which must hold the thresholds' relmse and flip), thresholds and
    warm stage times (ms) of one scene; see the module docstring. ``visibility_figure``: the
    figure that "visibility error" weighs (``Result.parts["visibility figure"]``,
    ``envelope.visibility_relmse``; None where the medium does not scatter)."""
    settings = settings or Settings()
    path = scene_path(scene)
    stem = os.path.splitext(os.path.basename(path))[0]
    setup = load_scene(path, **({"res": res} if res else {}))
    runs = [render(setup, settings) for _ in range(repeats + 1)]
    result = runs[-1]
    full, ins, source = oracle_images(setup, stem, settings.subpixels > 1)
    volpath = volpath_images(setup, stem) if settings.subpixels > 1 else {}
    limits, reason = thresholds(scene_metadata(path))
    row = {"scene": stem, "resolution": f"{setup.camera.width}x{setup.camera.height}",
           "reference": source, "thresholds": limits, "threshold_reason": reason}
    ok = True
    for term, ref, img in (("inscatter", ins, result.inscatter), ("full", full, result.image)):
        row[term] = {m: float(metrics.compute(m, ref, img)) for m in measures}
        ok &= all(row[term][m] <= limits[m] for m in limits)
        if term in volpath:          # antialiased renders: also a Z-test against volpath
            mean, var = volpath[term]
            row[term]["volpath_ztest"] = float(metrics.compute(
                "ztest_pass_rate", mean, img, reference_variance=var))
            row[term]["volpath_bias_percent"] = float(metrics.compute("bias_percent", mean, img))
    row["pass"] = bool(ok)
    row["warnings"] = sorted(result.warnings)
    row["visibility_figure"] = result.parts.get("visibility figure")   # "visibility error"'s
    timed = runs[1:] or runs           # repeats = 0: the one (compiling) render
    row["timings_ms"] = {}
    for k in result.timings:           # each stage over the lights ("<id>/<stage>")
        stage = k.split("/")[-1]
        row["timings_ms"][stage] = row["timings_ms"].get(stage, 0.0) + 1e3 * float(
            np.median([r.timings[k] for r in timed]))
    st = result.stages                                                # every pass's, summed
    row["slices"] = sum(int(st[p + "alphas"].shape[0]) for p in pass_prefixes(st, "alphas"))
    row["mean_iterations"] = sum(float(st[p + "iterations"].mean())
                                 for p in pass_prefixes(st, "iterations"))
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        write_exr(os.path.join(out_dir, f"{stem}.exr"), result.image)
        write_exr(os.path.join(out_dir, f"{stem}_inscatter.exr"), result.inscatter)
        from epi_scatter.dump import _png
        _png(os.path.join(out_dir, f"{stem}.png"), result.image)
        with open(os.path.join(out_dir, f"{stem}_metrics.json"), "w") as f:
            json.dump(row, f, indent=2)
    return row


DRIFT = 0.25     # a figure may exceed its record by this share before it counts as a regression
RECORD = os.path.join(ROOT, "reports", "accuracy.json")


def recorded(stem: str, path: str = RECORD) -> dict | None:
    """The committed row of scene ``stem`` in the accuracy record ``path`` (None: none)."""
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        rows = json.load(f)["rows"]
    return next((r for r in rows if r["scene"] == stem), None)


def regressions(row: dict, record: dict | None, margin: float = DRIFT) -> list[str]:
    """What ``row`` (``compare_scene``) does wrong: each threshold crossed, and each relMSE or
    FLIP of either term more than ``margin`` above the ``record`` row (None: no record)."""
    out = []
    for term in ("inscatter", "full"):
        for m, limit in row["thresholds"].items():
            if not row[term][m] <= limit:
                out.append(f"{row['scene']} {term} {m} {row[term][m]:.3g} > threshold {limit:g}")
        for m in ("relmse", "flip") if record else ():
            if not row[term][m] <= (1 + margin) * record[term][m]:
                out.append(f"{row['scene']} {term} {m} {row[term][m]:.3g} > {1 + margin:g} x "
                           f"the record {record[term][m]:.3g}")
    return out


def provenance() -> dict:
    import drjit
    import mitsuba
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True,
                                capture_output=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    return {"commit": commit, "mitsuba": mitsuba.__version__, "drjit": drjit.__version__,
            "cores": os.cpu_count(), "machine": platform.machine(), "python": platform.python_version(),
            "load_1min": round(os.getloadavg()[0], 2)}     # at the start: others' load too


def accuracy_table(stems=None, settings: Settings | None = None,
                   output: str = os.path.join(ROOT, "reports", "accuracy"),
                   res: int | None = None) -> list[dict]:
    """Rows of ``compare_scene`` for ``stems`` (default: all scenes) at ``res`` x ``res``
    (default: each scene's own; the oracle is rendered where no committed reference has that
    size), written as .md and .json."""
    from tqdm import tqdm
    settings = settings or Settings()
    stems = stems or sorted(f[:-4] for f in os.listdir(SCENE_DIR) if f.endswith(".xml"))
    rows = [compare_scene(s, settings, res=res) for s in tqdm(stems, desc="scenes", unit="scene")]
    command = "epi-scatter accuracy" + (f" --res {res}" if res else "")
    doc = {"settings": {k: str(v) for k, v in vars(settings).items()}, "provenance": provenance(),
           "command": command, "rows": rows}
    os.makedirs(os.path.dirname(os.path.abspath(output)), exist_ok=True)
    with open(output + ".json", "w") as f:
        json.dump(doc, f, indent=2)
    stages = [k for k in rows[0]["timings_ms"] if k != "total"] + ["total"]
    changed = {f.name: getattr(settings, f.name) for f in dataclasses.fields(settings)
               if getattr(settings, f.name) != f.default}
    lines = [f"# Accuracy against the {'antialiased' if settings.subpixels > 1 else 'pixel-centre'}"
             " oracle", "",
             f"Produced by `{command}` ("
             + (", ".join(f"{k}={v}" for k, v in changed.items()) or "default settings") + "; "
             f"commit {doc['provenance']['commit']}, {doc['provenance']['cores']} cores). "
             "relMSE, SMAPE and MAPE after dividing both images by the reference's 99th "
             "percentile (validation/metrics.py); FLIP is HDR-FLIP mean; times are medians of "
             "3 warm renders in ms.", "",
             "| scene | res | slices | term | relMSE | FLIP | SMAPE | ΔE ITP | bias % | "
             "Z-test vs volpath | pass |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for term in ("inscatter", "full"):
            m = r[term]
            lines.append(f"| {r['scene']} | {r['resolution']} | {r['slices']} | {term} | "
                         f"{m['relmse']:.2e} | {m['flip']:.4f} | {m['smape']:.2e} | "
                         f"{m['delta_e_itp']:.3f} | {m['bias_percent']:+.3f} | "
                         + (f"{m['volpath_ztest']:.4f}" if "volpath_ztest" in m else "–")
                         + f" | {'yes' if r['pass'] else '**no**'} |")
    lines += ["", "Warnings against the promise (in-scatter relMSE <= "
              f"{envelope.TABLE_RELMSE:g}, docs/design.md §6b): "
              + ", ".join(f"{v} {k}" for k, v in Counter(
                  envelope_verdict(r) for r in rows).items()) + ".", "",
              "| scene | in-scatter relMSE | visibility figure | warnings | verdict |",
              "|---|---|---|---|---|"]
    lines += [f"| {r['scene']} | {r['inscatter']['relmse']:.2e} | "
              + ("–" if r["visibility_figure"] is None else f"{r['visibility_figure']:.2e}")
              + f" | {', '.join(r['warnings']) or '–'} | {envelope_verdict(r)} |" for r in rows]
    lines += ["", "Time per stage (ms, warm median):", "",
              "| scene | " + " | ".join(stages) + " |", "|---" * (len(stages) + 1) + "|"]
    for r in rows:
        lines.append(f"| {r['scene']} | " + " | ".join(f"{r['timings_ms'].get(s, 0):.1f}"
                                                      for s in stages) + " |")
    with open(output + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    return rows
