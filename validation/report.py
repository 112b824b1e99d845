"""The accuracy report: one static HTML page (``index.html`` and its images in one folder; it
opens from disk, needs no server and no network, and refers only to files inside its folder).

    epi-scatter report [--scenes STEM ...] [--res N] -o reports/report

Per scene: reference (the pixel-centre oracle; the antialiased one when ``subpixels > 1``),
ours and the signed relative error map, at one exposure (the reference's 99th percentile,
``metrics.reference_scale``, maps to white at EV 0); a flip-book of reference and ours with an
exposure control (PNGs pre-rendered at ``EXPOSURES`` stops); the same for the in-scatter term;
every metric of ``validation.metrics.METRICS`` for both terms, coloured against the scene's
thresholds (``validation.accuracy.thresholds``); the stages (depth, shadow map, rectified map
and slice grid, min-max tree levels of one slice, low-rank tables, lit intervals per pixel);
the benchmark JSON/PNG found under ``reports/`` at generation time; provenance. At the top: the
worst scene and metric, and the regressions against the ``results.json`` the target folder
held before (a scene that failed or stopped passing, or a thresholded metric more than
``REGRESSION_FACTOR`` times worse).

A scene that cannot be found, loaded, referenced or rendered is marked failed with the reason,
and the report is still written; the exit status is then 1 (0 when every scene rendered,
whether or not it met its thresholds; 2 for an unusable output folder). The report is built in
a temporary folder next to the target and renamed over it when complete.
"""
from __future__ import annotations

import argparse
import datetime
import glob
import html
import json
import math
import os
import re
import shutil
import sys
import tempfile
import time

import numpy as np

from validation.accuracy import (ROOT, oracle_images, provenance, scene_metadata, scene_path,
                                 thresholds, volpath_images)

EXPOSURES = (-2, -1, 0, 1, 2)   # stops of the flip-book's pre-rendered PNGs
ERROR_EPS = 0.01          # relative error denominator: |ref| + ERROR_EPS * reference scale
REGRESSION_FACTOR = 1.1   # a thresholded metric this many times its previous value regresses
TERMS = ("inscatter", "full")
BENCH_PATTERNS = ("bench/**/*.json", "bench/**/*.png", "bench/**/*.md", "bench_*.json",
                  "bench_*.png", "peers_*.json", "peers_*.png")


def esc(value) -> str:
    """HTML text/attribute escaping of anything that comes from a scene, file or metadata."""
    return html.escape(str(value), quote=True)


def slug(text: str) -> str:
    """A file-name-safe version of ``text`` (letters, digits, ``_ . -``)."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", text) or "_"


# ------------------------------------------------------------------------------ images
def tonemap(image: np.ndarray, scale: float, stops: float = 0.0) -> np.ndarray:
    """8-bit sRGB of ``image * 2^stops / scale`` clipped to [0, 1] (``scale`` maps to white)."""
    x = np.clip(np.nan_to_num(np.asarray(image, np.float64) * 2.0 ** stops / max(scale, 1e-30)),
                0, 1)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    return (srgb * 255 + 0.5).astype(np.uint8)


def signed_relative_error(ref: np.ndarray, test: np.ndarray) -> np.ndarray:
    """Per-pixel ``(Y_test - Y_ref) / (|Y_ref| + ERROR_EPS * s)`` of the Rec. 709 luminance Y,
    ``s`` the reference's 99th percentile (the normalisation of validation/metrics.py)."""
    from validation.metrics import luminance, reference_scale
    y_ref, y_test = luminance(ref), luminance(test)
    return (y_test - y_ref) / (np.abs(y_ref) + ERROR_EPS * reference_scale(ref))


def _nice_ceil(x: float) -> float:
    """Smallest of 1, 2, 5 x 10^k that is >= x (x > 0)."""
    k = math.floor(math.log10(x))
    return next(m * 10.0 ** k for m in (1, 2, 5, 10) if m * 10.0 ** k >= x * (1 - 1e-12))


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path: str) -> None:
    """Save a figure as a 256-colour PNG (plots need no more; a third of the size)."""
    import io
    from PIL import Image
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=72)
    _plt().close(fig)
    Image.open(buf).convert("RGB").quantize(256).save(path, optimize=True)


def _heatmap(path, data, title, label, cmap="magma", **imshow):
    """One image panel with a colour bar; non-finite values drawn in grey."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.6, 3.8))
    a = np.ma.masked_invalid(np.asarray(data, np.float64))
    cm = plt.get_cmap(cmap).with_extremes(bad="#888888")
    im = ax.imshow(a, cmap=cm, interpolation="nearest", **imshow)
    fig.colorbar(im, ax=ax, label=label)
    ax.set(title=title, xticks=[], yticks=[])
    fig.tight_layout()
    _save(fig, path)


def error_map(path, ref, test, title) -> float:
    """Signed relative error map (``signed_relative_error``) with a symmetric colour bar whose
    limit is the 99th percentile of |error| rounded up to 1, 2, 5 x 10^k; returns the limit."""
    err = signed_relative_error(ref, test)
    lim = _nice_ceil(max(float(np.percentile(np.abs(err), 99)), 1e-6))
    _heatmap(path, err, title, "(ours - ref) / (|ref| + 0.01 s)", "RdBu_r", vmin=-lim, vmax=lim)
    return lim


def _rectified_figure(path, stages, chosen, image):
    plt = _plt()
    rect, S = stages["rectified"], stages["rectified"].shape[0]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    cm = plt.get_cmap("viridis").with_extremes(bad="white")
    im = ax[0].imshow(np.ma.masked_invalid(rect), aspect="auto", cmap=cm, interpolation="nearest",
                      extent=(0, math.pi, S - 0.5, -0.5))
    ax[0].axhline(chosen, color="red", lw=0.8)
    fig.colorbar(im, ax=ax[0], label="B: occluder view angle (rad); white: +-inf")
    ax[0].set(title=f"rectified map ({S} slices; red: slice {chosen})", xlabel="gamma (rad)",
              ylabel="slice")
    coord = stages["slice"]
    step = max(1, S // 24)
    ax[1].imshow(image)
    ax[1].contour(coord, levels=np.arange(0, S, step), colors="#66ccff", linewidths=0.5)
    ax[1].contour(coord, levels=[chosen], colors="red", linewidths=1.0)
    ax[1].set(title=f"slice grid on screen (every {step} slices)", xticks=[], yticks=[])
    fig.tight_layout()
    _save(fig, path)


def _minmax_figure(path, stages, chosen, levels=6):
    """Min-max bands of ``levels`` tree levels of one slice (heap: root 1, leaves n..2n-1)."""
    plt = _plt()
    tmin, tmax = stages["minmax_min"][chosen], stages["minmax_max"][chosen]
    n = tmin.size // 2
    depth = int(round(math.log2(n)))
    shown = sorted(set(np.linspace(0, depth, levels).round().astype(int)))
    fig, axes = plt.subplots(len(shown), 1, figsize=(8, 1.3 * len(shown) + 0.6), sharex=True)
    for ax, lev in zip(np.atleast_1d(axes), shown):
        k = np.arange(2 ** lev, 2 ** (lev + 1))
        edges = np.arange(2 ** lev + 1) * (n / 2 ** lev)
        lo, hi = (np.clip(np.asarray(t[k], np.float64), 0, math.pi) for t in (tmin, tmax))
        ax.stairs(hi, edges, baseline=lo, fill=True, color="#4c72b0", alpha=0.5)
        ax.stairs(hi, edges, color="#c44e52", lw=0.8)     # max
        ax.stairs(lo, edges, color="#2a4d8f", lw=0.8)     # min
        ax.set_ylim(0, math.pi * 1.05)
        ax.set_ylabel(f"level {lev}", fontsize=8)
    np.atleast_1d(axes)[0].set_title(f"min-max tree of slice {chosen}: [min, max] of B per node "
                                     "(+inf drawn at pi, -inf at 0)", fontsize=9)
    np.atleast_1d(axes)[-1].set_xlabel("gamma sample")
    fig.tight_layout()
    _save(fig, path)


def _intervals_figure(path, stages):
    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(9.2, 3.8))
    for a, key, title in ((ax[0], "intervals", "lit intervals per pixel"),
                          (ax[1], "iterations", "tree nodes visited per pixel")):
        data = stages[key].reshape(stages[key].shape[:2] + (-1,)).mean(axis=2)
        im = a.imshow(data, cmap="inferno", interpolation="nearest")
        fig.colorbar(im, ax=a)
        a.set(title=f"{title} (max {stages[key].max()})", xticks=[], yticks=[])
    fig.tight_layout()
    _save(fig, path)


def _shadow_map_figure(path, smap):
    plt = _plt()
    fig, ax = plt.subplots(1, len(smap), figsize=(2.2 * len(smap) + 1, 2.6), squeeze=False)
    finite = smap[np.isfinite(smap)]
    hi = float(finite.max()) if finite.size else 1.0
    for f, a in enumerate(ax[0]):
        im = a.imshow(np.ma.masked_invalid(smap[f]), cmap="magma", vmin=0, vmax=hi)
        a.set(title=f"face {f}", xticks=[], yticks=[])
    fig.colorbar(im, ax=ax[0].tolist(), label="distance to the light")
    _save(fig, path)


def choose_slice(stages) -> int:
    """The slice of the pixel with the most lit intervals (the busiest tree traversal)."""
    coord = stages["slice"].reshape(-1)[int(np.argmax(stages["intervals"].reshape(-1)))]
    return int(np.clip(round(float(coord)), 0, stages["rectified"].shape[0] - 1))


def stage_images(folder, prefix, result, image8) -> dict:
    """Stage figures of ``result`` as ``{name: file}`` (relative to ``folder``); ``image8``
    (8-bit RGB) underlies the slice grid."""
    from epi_scatter.dump import _plot_tables, pass_prefixes
    st, out = result.stages, {}

    def name(key):
        out[key] = f"{prefix}_stage_{key.replace('/', '-')}.png"
        return os.path.join(folder, out[key])
    from matplotlib.colors import LogNorm
    depth = np.where(np.isfinite(st["depth"]) & (st["depth"] > 0), st["depth"], np.nan)
    _heatmap(name("depth"), depth, "depth (far clip where no surface)", "distance to the camera",
             norm=LogNorm())
    # one set per light pass: "" for one light, "<id>/" (and "<channel>/") for several
    for pre in pass_prefixes(st, "rectified") or pass_prefixes(st, "shadow_map"):
        sub = {k[len(pre):]: st[k] for k in st if k.startswith(pre)}
        if "shadow_map" in sub:
            _shadow_map_figure(name(pre + "shadow_map"), sub["shadow_map"])
        if "rectified" in sub:
            chosen = choose_slice(sub)
            _rectified_figure(name(pre + "rectified"), sub, chosen, image8)
            _minmax_figure(name(pre + "minmax"), sub, chosen)
            if "lowrank_A" in sub:              # the sun's passes have no tables
                _plot_tables(name(pre + "tables"), sub)
            _intervals_figure(name(pre + "intervals"), sub)
    return out


# ------------------------------------------------------------------------------ one scene
def scene_metrics(ref, img, volpath=None) -> dict:
    """Every metric of ``metrics.METRICS`` of ``img`` against ``ref``; ``ztest_pass_rate``
    needs a variance: against the volpath ``(mean, variance)`` when given, else None."""
    from validation import metrics
    out = {}
    for name in metrics.METRICS:
        if name == "ztest_pass_rate":
            out[name] = (None if volpath is None else
                         float(metrics.compute(name, volpath[0], img, reference_variance=volpath[1])))
        else:
            out[name] = float(metrics.compute(name, ref, img))
    return out


def _write_png(path, rgb8):
    """8-bit RGB as PNG; grey images (R = G = B) as one channel."""
    from PIL import Image
    grey = bool(np.all(rgb8 == rgb8[..., :1]))
    Image.fromarray(rgb8[..., 0] if grey else rgb8, "L" if grey else "RGB").save(path, optimize=True)


def scene_report(scene: str, folder: str, settings, res: int | None = None,
                 compute_missing: bool = False, exr: bool = True) -> dict:
    """Render one scene, measure it and write its images into ``folder``; the entry of
    ``results.json`` (``status`` "ok" or "failed" with ``error``; ``images`` for the page)."""
    from epi_scatter import load_scene, render
    from epi_scatter.exr import write_exr
    from validation.metrics import reference_scale
    entry = {"scene": str(scene), "name": str(scene), "description": "", "status": "failed",
             "error": None}
    step = "finding the scene"
    try:
        path = scene_path(scene)
        stem = os.path.splitext(os.path.basename(path))[0]
        entry.update(scene=stem, name=stem, file=os.path.relpath(path, ROOT))
        step = f"reading the metadata of {path}"
        meta = scene_metadata(path)
        entry.update(name=str(meta.get("name", stem)), description=str(meta.get("description", "")))
        limits, reason = thresholds(meta)
        entry.update(thresholds=limits, threshold_reason=reason)
        step = f"loading {path}"
        setup = load_scene(path, **({"res": res} if res else {}))
        entry["resolution"] = f"{setup.camera.width}x{setup.camera.height}"
        step = "getting the reference"
        aa = settings.subpixels > 1
        refs = dict(zip(("full", "inscatter", "source"),
                        oracle_images(setup, stem, aa, compute=compute_missing)))
        entry["reference"] = refs["source"]
        volpath = volpath_images(setup, stem) if aa else {}
        step = "rendering"
        render(setup, settings)                      # compiles the kernels; not timed
        result = render(setup, settings)
        entry["timings_ms"] = {k: 1e3 * v for k, v in result.timings.items()}
        entry["skipped"] = dict(result.skipped)
        entry["warnings"] = dict(result.warnings)
        step = "computing the metrics"
        ours = {"full": result.image, "inscatter": result.inscatter}
        entry["metrics"] = {t: scene_metrics(refs[t], ours[t], volpath.get(t)) for t in TERMS}
        entry["pass"] = all(entry["metrics"][t][m] <= limits[m] for t in TERMS for m in limits)
        step = "writing the images"
        prefix = slug(stem)
        images = {}
        for t in TERMS:
            scale = reference_scale(refs[t])
            for which, img in (("ref", refs[t]), ("ours", ours[t])):
                for ev in EXPOSURES:
                    _write_png(os.path.join(folder, f"{prefix}_{t}_{which}_ev{ev}.png"),
                               tonemap(img, scale, ev))
                if exr:
                    images[f"{t}_{which}_exr"] = f"{prefix}_{t}_{which}.exr"
                    write_exr(os.path.join(folder, images[f"{t}_{which}_exr"]), img)
            images[f"{t}_error"] = f"{prefix}_{t}_error.png"
            entry.setdefault("error_limit", {})[t] = error_map(
                os.path.join(folder, images[f"{t}_error"]), refs[t], ours[t],
                f"{t}: signed relative error")
            if exr:
                images[f"{t}_error_exr"] = f"{prefix}_{t}_error.exr"
                write_exr(os.path.join(folder, images[f"{t}_error_exr"]),
                          signed_relative_error(refs[t], ours[t]).astype(np.float32))
        images["stages"] = stage_images(folder, prefix, result,
                                        tonemap(result.image, reference_scale(refs["full"])))
        entry["images"] = images
        entry["status"] = "ok"
    except Exception as exc:   # noqa: BLE001  (any failure marks this scene failed, not the report)
        entry["error"] = f"{step}: {type(exc).__name__}: {exc}"
    return entry


# ------------------------------------------------------------------------------ summary
def _ratios(entry):
    """{(term, metric): value / threshold} of a rendered scene."""
    return {(t, m): entry["metrics"][t][m] / lim for t in TERMS
            for m, lim in entry["thresholds"].items() if lim > 0}


def summary(entries: list[dict]) -> dict:
    """Counts, the failed scenes, and the worst (scene, term, metric) by value / threshold."""
    ok = [e for e in entries if e["status"] == "ok"]
    out = {"scenes": len(entries), "rendered": len(ok), "passed": sum(e["pass"] for e in ok),
           "failed": [e["scene"] for e in entries if e["status"] != "ok"],
           "over_threshold": [e["scene"] for e in ok if not e["pass"]], "worst": None}
    worst = [(r, e["scene"], t, m, e["metrics"][t][m], e["thresholds"][m])
             for e in ok for (t, m), r in _ratios(e).items()]
    if worst:
        r, scene, t, m, v, lim = max(worst)
        out["worst"] = {"scene": scene, "term": t, "metric": m, "value": v, "threshold": lim,
                        "ratio": r}
    return out


def regressions(old: dict | None, entries: list[dict]) -> list[str]:
    """What got worse since the ``old`` results.json: a scene that rendered and now fails, one
    that passed and now misses a threshold, a thresholded metric > REGRESSION_FACTOR x worse."""
    if not old:
        return []
    before = {e["scene"]: e for e in old.get("scenes", [])}
    out = []
    for e in entries:
        o = before.get(e["scene"])
        if o is None or o.get("status") != "ok":
            continue
        if e["status"] != "ok":
            out.append(f"{e['scene']}: rendered before, failed now")
            continue
        if o.get("pass") and not e["pass"]:
            out.append(f"{e['scene']}: passed before, misses its thresholds now")
        for t in TERMS:
            for m in e["thresholds"]:
                was, now = o.get("metrics", {}).get(t, {}).get(m), e["metrics"][t][m]
                if was is not None and now > REGRESSION_FACTOR * was and now > 0:
                    out.append(f"{e['scene']}: {m} ({t}) {was:.3g} -> {now:.3g}")
    return out


# ------------------------------------------------------------------------------ benchmark
def collect_bench(reports_dir: str, folder: str) -> list[dict]:
    """Copy the benchmark JSON/PNG files under ``reports_dir`` into ``folder/bench``;
    [{source, file, kind, data}] in name order."""
    found = sorted({p for pat in BENCH_PATTERNS
                    for p in glob.glob(os.path.join(reports_dir, pat), recursive=True)})
    out = []
    for p in found:
        rel = os.path.relpath(p, reports_dir)
        dest = os.path.join("bench", slug(rel))
        os.makedirs(os.path.join(folder, "bench"), exist_ok=True)
        shutil.copyfile(p, os.path.join(folder, dest))
        item = {"source": os.path.join("reports", rel), "file": dest,
                "kind": os.path.splitext(p)[1][1:], "data": None}
        if item["kind"] == "md":
            with open(p, encoding="utf-8") as f:
                item["data"] = f.read()
        elif item["kind"] == "json":
            try:
                with open(p) as f:
                    item["data"] = json.load(f)
            except (OSError, ValueError) as exc:
                item["data"] = {"error": f"could not read {rel}: {exc}"}
        out.append(item)
    return out


def _flat(row: dict, prefix="") -> dict:
    """One level of nested dicts flattened to ``a.b`` keys; scalars only."""
    out = {}
    for k, v in row.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        elif isinstance(v, (int, float, str, bool)) or v is None:
            out[prefix + k] = v
    return out


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "n/a" if v is None else str(v)


def _table(rows: list[dict], cls="data") -> str:
    cols = list(dict.fromkeys(k for r in rows for k in r))
    head = "".join(f"<th>{esc(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{esc(_fmt(r.get(c)))}</td>" for c in cols) + "</tr>"
                   for r in rows)
    return f'<table class="{cls}"><tr>{head}</tr>{body}</table>'


def _ratios_table(ratios: dict) -> str:
    """``{scene: {term: {peer: {error level: ratio}}}}`` of a bench sweep (validation.bench)
    as one table of peer time / our time at equal error."""
    from validation.bench import _fmt_ratio
    rows = [dict(scene=s, term=t, peer=m, **{f"at relMSE {k}": _fmt_ratio(r) for k, r in lv.items()})
            for s, terms in ratios.items() for t, peers in terms.items() for m, lv in peers.items()]
    return "<p>peer time / our time at equal error:</p>" + _table(rows)


def _bench_html(items: list[dict]) -> str:
    if not items:
        return ("<p>Benchmark: <b>not run</b> (no bench JSON or PNG under reports/ when this "
                "report was generated; <code>make bench</code> writes them).</p>")
    parts = []
    if not any(it["source"].startswith(os.path.join("reports", "bench", "")) for it in items):
        parts.append("<p>Benchmark sweep (reports/bench/, time against error of ours and the "
                     "peers): <b>not run</b> when this report was generated.</p>")
    for it in items:
        parts.append(f"<h3>{esc(it['source'])}</h3>")
        if it["kind"] == "png":
            parts.append(f'<img class="plot" src="{esc(it["file"])}" alt="{esc(it["source"])}">')
            continue
        d = it["data"]
        if it["kind"] == "md":
            parts.append(f"<details open><summary>text</summary><pre>{esc(d)}</pre></details>")
            continue
        rows = d.get("rows") if isinstance(d, dict) else None
        if isinstance(d, dict) and isinstance(d.get("ratios"), dict):
            parts.append(_ratios_table(d["ratios"]))
        elif isinstance(rows, list) and rows and all(isinstance(r, dict) for r in rows):
            flat = [_flat(r) for r in rows]
            base = next((r for r in flat if r.get("method") == "epipolar"), None)
            for r in flat:   # ratios against our own row, where the file has one
                for k in ("ms.total", "relmse"):
                    if base and isinstance(r.get(k), float) and base.get(k):
                        r[f"{k} / epipolar"] = r[k] / base[k]
            parts.append(_table(flat))
        elif isinstance(d, dict) and isinstance(d.get("stages_ms"), dict):
            parts.append(_table([dict(stage=k, **_flat(v)) for k, v in d["stages_ms"].items()]))
        parts.append(f'<details><summary>JSON (<a href="{esc(it["file"])}">file</a>)</summary>'
                     f"<pre>{esc(json.dumps(d, indent=1))}</pre></details>")
    return "\n".join(parts)


# ------------------------------------------------------------------------------ HTML
CSS = """
body{font-family:sans-serif;margin:1.5em;max-width:1400px;color:#222}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #bbb;padding:2px 6px;
font-size:13px;text-align:right}th{background:#eee}td.pass{background:#c8f0c8}
td.fail{background:#f6c0c0}.failed{border:2px solid #c00;padding:.5em;background:#fee}
.row{display:flex;flex-wrap:wrap;gap:10px;align-items:flex-start}figure{margin:0}
figcaption{font-size:12px;color:#555;max-width:300px}img.hdr{width:256px;image-rendering:pixelated}
img.plot{max-width:100%}.summary{background:#f4f4f4;padding:.6em 1em}pre{font-size:11px;
max-height:300px;overflow:auto;background:#f8f8f8}.regress{color:#b00}
"""

JS = """
function showFlip(box){
  var ev=box.querySelector('input').value, which=box.dataset.which;
  box.querySelector('img').src=box.dataset.base+which+'_ev'+ev+'.png';
  box.querySelector('.label').textContent=(which=='ref'?'reference':'ours')+', EV '+ev;
}
document.querySelectorAll('.flip').forEach(function(box){
  box.querySelector('input').addEventListener('input',function(){showFlip(box);});
  var flip=function(){box.dataset.which=box.dataset.which=='ref'?'ours':'ref';showFlip(box);};
  box.querySelector('button').addEventListener('click',flip);
  box.querySelector('img').addEventListener('click',flip);
});
"""


def _figure(src, caption, cls="hdr"):
    return (f'<figure><img class="{cls}" src="{esc(src)}" alt="{esc(caption)}">'
            f"<figcaption>{esc(caption)}</figcaption></figure>")


def _metrics_table(e) -> str:
    from validation import metrics
    head = "<tr><th>metric</th>" + "".join(f"<th>{t}</th>" for t in TERMS) + "<th>threshold</th></tr>"
    rows = []
    for m in metrics.METRICS:
        lim = e["thresholds"].get(m)
        cells = []
        for t in TERMS:
            v = e["metrics"][t][m]
            cls = "" if lim is None or v is None else ("pass" if v <= lim else "fail")
            title = ' title="needs a volpath variance: subpixels > 1 and a committed volpath ' \
                    'reference at this resolution"' if v is None else ""
            cells.append(f'<td class="{cls}" data-term="{t}" data-metric="{m}"{title}>'
                         f"{_fmt(v)}</td>")
        rows.append(f"<tr><th>{m}</th>{''.join(cells)}<td>{'' if lim is None else _fmt(lim)}</td></tr>")
    return f'<table class="metrics" data-scene="{esc(e["scene"])}">{head}{"".join(rows)}</table>'


def _scene_html(e) -> str:
    title = f"{e['name']} ({e['scene']})" if e["name"] != e["scene"] else e["scene"]
    out = [f'<section id="{esc(slug(e["scene"]))}"><h2>{esc(title)}</h2>',
           f'<p class="description">{esc(e["description"])}</p>']
    if e["status"] != "ok":
        out.append(f'<p class="failed"><b>FAILED</b>: {esc(e["error"])}</p></section>')
        return "\n".join(out)
    verdict = "within its thresholds" if e["pass"] else "<b>over its thresholds</b>"
    out.append(f"<p>{esc(e['resolution'])}, reference: {esc(e['reference'])}; {verdict}"
               + (f" (threshold note: {esc(e['threshold_reason'])})" if e.get("threshold_reason")
                  else "") + "</p>")
    out.append(_metrics_table(e))
    img, prefix = e["images"], slug(e["scene"])
    for t in TERMS:
        label = "in-scatter only" if t == "inscatter" else "full image"
        base = f"{prefix}_{t}_"
        links = " ".join(f'<a href="{esc(img[k])}">{k.split("_")[1]} EXR</a>'
                         for k in (f"{t}_ref_exr", f"{t}_ours_exr", f"{t}_error_exr") if k in img)
        out.append(f"<h3>{label}</h3><div class=\"row\">"
                   + _figure(base + "ref_ev0.png", "reference, EV 0 (white = its 99th percentile)")
                   + _figure(base + "ours_ev0.png", "ours, same exposure")
                   + _figure(img[f"{t}_error"], f"signed relative error of the luminance, colour "
                             f"bar to +-{e['error_limit'][t]:g}", "plot")
                   + f'<div class="flip" data-base="{esc(base)}" data-which="ref">'
                   f'<img class="hdr" src="{esc(base)}ref_ev0.png" alt="flip-book {label}" '
                   f'title="click: reference / ours"><br><button>reference / ours</button> '
                   f'<input type="range" min="{min(EXPOSURES)}" max="{max(EXPOSURES)}" step="1" '
                   f'value="0" aria-label="exposure (stops)"> <span class="label">reference, EV 0'
                   f"</span></div></div><p>{links}</p>")
    st = img["stages"]
    out.append("<h3>stages</h3><div class=\"row\">"
               + "".join(_figure(src, key, "plot") for key, src in st.items()) + "</div>")
    if e.get("warnings"):
        out.append("<p class=\"regress\">warnings: " + "; ".join(
            f"{esc(k)}: {esc(v)}" for k, v in e["warnings"].items()) + "</p>")
    if e["skipped"]:
        out.append("<p>skipped: " + "; ".join(f"{esc(k)}: {esc(v)}" for k, v in e["skipped"].items())
                   + "</p>")
    out.append("</section>")
    return "\n".join(out)


def _summary_html(doc) -> str:
    s, lines = doc["summary"], []
    lines.append(f"<p>{s['rendered']} of {s['scenes']} scenes rendered, {s['passed']} within "
                 "their thresholds.</p>")
    if s["failed"]:
        lines.append("<p class=\"regress\">failed: " + ", ".join(
            f'<a href="#{esc(slug(n))}">{esc(n)}</a>' for n in s["failed"]) + "</p>")
    if s["over_threshold"]:
        lines.append("<p class=\"regress\">over their thresholds: "
                     + ", ".join(esc(n) for n in s["over_threshold"]) + "</p>")
    w = s["worst"]
    if w:
        lines.append(f"<p>worst scene: <b>{esc(w['scene'])}</b>; worst metric: {esc(w['metric'])} "
                     f"({esc(w['term'])}) = {w['value']:.4g}, {w['ratio']:.3g} x its threshold "
                     f"{w['threshold']:g}.</p>")
    if doc["previous"] is None:
        lines.append("<p>regressions: no previous report in this folder.</p>")
    elif doc["regressions"]:
        lines.append(f"<p class=\"regress\">regressions against the previous report "
                     f"({esc(doc['previous'])}):</p><ul>"
                     + "".join(f"<li>{esc(r)}</li>" for r in doc["regressions"]) + "</ul>")
    else:
        lines.append(f"<p>regressions against the previous report ({esc(doc['previous'])}): none.</p>")
    return '<div class="summary">' + "\n".join(lines) + "</div>"


def _provenance_html(doc, entries) -> str:
    prov = dict(doc["provenance"], date=doc["date"], command=doc["command"])
    ok = [e for e in entries if e["status"] == "ok"]
    times = [dict(scene=e["scene"], **{k: v for k, v in e["timings_ms"].items()}) for e in ok]
    return ("<h2>provenance</h2>" + _table([prov]) + "<h3>settings</h3>" + _table([doc["settings"]])
            + "<h3>time per stage (ms, one warm render each)</h3>"
            + (_table(times) if times else "<p>no scene rendered</p>"))


def page(doc: dict, bench: list[dict]) -> str:
    """The whole index.html."""
    entries = doc["scenes"]
    toc = " · ".join(f'<a href="#{esc(slug(e["scene"]))}">{esc(e["scene"])}</a>' for e in entries)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<title>epi_scatter accuracy report</title>"
            f"<style>{CSS}</style></head><body>\n<h1>epi_scatter accuracy report</h1>\n"
            f"<p>generated {esc(doc['date'])} at commit {esc(doc['provenance']['commit'])} by "
            f"<code>{esc(doc['command'])}</code>; numbers in <a href=\"results.json\">"
            f"results.json</a>.</p>\n{_summary_html(doc)}\n<p>{toc}</p>\n"
            + "\n".join(_scene_html(e) for e in entries)
            + "\n<h2>benchmark</h2>\n" + _bench_html(bench) + "\n"
            + _provenance_html(doc, entries) + f"\n<script>{JS}</script>\n</body></html>\n")


# ------------------------------------------------------------------------------ driver
def _check_target(out: str) -> None:
    """Refuse to replace a folder that is not a report (it would be deleted)."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"-o {out}: exists and is not a folder")
    if os.path.isdir(out) and os.listdir(out) and not os.path.isfile(os.path.join(out, "results.json")):
        raise ValueError(f"-o {out}: refusing to replace a non-empty folder that is not a report "
                         "(no results.json in it)")


def generate(scenes, out: str, settings=None, res: int | None = None,
             compute_missing: bool = False, exr: bool = True,
             reports_dir: str = os.path.join(ROOT, "reports"), command: str = "") -> dict:
    """Write the report of ``scenes`` (stems or paths; default all) into ``out``; the results
    document (also ``out/results.json``)."""
    from tqdm import tqdm
    from epi_scatter import Settings
    settings = settings or Settings()
    out = os.path.abspath(out)
    _check_target(out)
    scenes = list(scenes) if scenes else sorted(
        f[:-4] for f in os.listdir(os.path.join(ROOT, "mitsuba_scenes")) if f.endswith(".xml"))
    old = None
    if os.path.isfile(os.path.join(out, "results.json")):
        try:
            with open(os.path.join(out, "results.json")) as f:
                old = json.load(f)
        except (OSError, ValueError) as exc:
            print(f"report: previous results.json unreadable ({exc}); no regression check",
                  file=sys.stderr)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".report-", dir=os.path.dirname(out))
    try:
        entries = []
        for s in tqdm(scenes, desc="report", unit="scene"):
            t0 = time.perf_counter()
            e = scene_report(s, tmp, settings, res, compute_missing, exr)
            e["seconds"] = time.perf_counter() - t0
            if e["status"] != "ok":
                tqdm.write(f"report: scene {s} FAILED: {e['error']}", file=sys.stderr)
            entries.append(e)
        doc = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
               "command": command or "validation.report.generate",
               "settings": {k: str(v) for k, v in vars(settings).items()},
               "resolution": res, "provenance": provenance(), "scenes": entries,
               "summary": summary(entries),
               "previous": None if old is None else f"{old.get('date')}, commit "
                                                    f"{old.get('provenance', {}).get('commit')}",
               "regressions": regressions(old, entries)}
        bench = collect_bench(reports_dir, tmp)
        doc["bench"] = [{k: b[k] for k in ("source", "file", "kind")} for b in bench]
        with open(os.path.join(tmp, "results.json"), "w") as f:
            json.dump(doc, f, indent=1)
        with open(os.path.join(tmp, "index.html"), "w", encoding="utf-8") as f:
            f.write(page(doc, bench))
        os.chmod(tmp, 0o755)
        if os.path.isdir(out):
            trash = tempfile.mkdtemp(prefix=".report-old-", dir=os.path.dirname(out))
            os.replace(out, os.path.join(trash, "old"))
            os.replace(tmp, out)
            shutil.rmtree(trash)
        else:
            os.replace(tmp, out)
    finally:
        if os.path.isdir(tmp):
            shutil.rmtree(tmp)
    return doc


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """The options of ``epi-scatter report`` (also used by validation.cli)."""
    from epi_scatter.cli import add_settings_arguments
    ap.add_argument("--scenes", nargs="*", help="scene stems or files (default: all)")
    ap.add_argument("-o", "--output", default=os.path.join("reports", "report"),
                    help="report folder (replaced whole; default reports/report)")
    ap.add_argument("--res", type=int, help="override the scenes' $res default")
    ap.add_argument("--compute-missing", action="store_true",
                    help="render the oracle now where no committed reference matches the "
                         "resolution (default: such a scene is marked failed)")
    ap.add_argument("--no-exr", dest="exr", action="store_false",
                    help="write PNGs only (the committed report: EXRs are large)")
    add_settings_arguments(ap)


def run(args, command: str) -> int:
    """Generate the report of parsed ``args``; exit status (module docstring)."""
    from epi_scatter.cli import settings_from_args
    try:
        doc = generate(args.scenes, args.output, settings_from_args(args), args.res, args.compute_missing,
                       args.exr, command=command)
    except (ValueError, OSError) as exc:
        print(f"epi-scatter report: error: {exc}", file=sys.stderr)
        return 2
    s = doc["summary"]
    print(f"wrote {os.path.join(args.output, 'index.html')}: {s['rendered']}/{s['scenes']} scenes "
          f"rendered, {s['passed']} within their thresholds"
          + (f"; FAILED: {', '.join(s['failed'])}" if s["failed"] else "")
          + (f"; regressions: {len(doc['regressions'])}" if doc["regressions"] else ""))
    return 1 if s["failed"] else 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(prog="epi-scatter report", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(ap)
    return run(ap.parse_args(argv), "epi-scatter report " + " ".join(argv))


if __name__ == "__main__":
    sys.exit(main())
