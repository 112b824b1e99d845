"""Mitsuba volpath ground truth with a per-pixel variance of the mean (docs/design.md §5).

The integrator is built here, whatever the scene file says: ``volpath`` with ``max_depth = 2``
(attenuated direct surface light + single scattering, nothing else). The scene is loaded by
``validation.oracle.load_setup`` (``optimize=False``; independent of the renderer's scene
extraction: any number of point, spot, projector and directional emitters); its film must use the ``box``
filter and its sensor the fog medium (both checked).

The ``spp`` samples per pixel are rendered in ``chunks`` independent renders of ``spp / chunks``
samples, chunk ``k`` with ``seed = k``. Per pixel the float64 sum and sum of squares of the
chunk means are accumulated; the outputs are

* ``mean = sum / K``,
* ``variance`` = the sample variance of the ``K`` chunk means divided by ``K``, i.e. the
  variance **of the mean** (what a Z-test needs).

Variants: ``full`` (the scene as it is) and ``inscatter`` (every BSDF's ``reflectance.value``
set to 0: only the medium's single scattering remains; a textured or non-diffuse BSDF is an
error).

Outputs in ``--out DIR``: ``<stem>_<variant>_mean.exr``, ``<stem>_<variant>_variance.exr``
(float32 RGB, ZIP) and ``<stem>_<variant>.json`` (settings, seeds, seconds, versions, scene
file hash, noise summary). While rendering, each finished chunk is written (atomically, by
the process that gathers it) to ``<stem>_<variant>.partial/chunk_<k>.npz`` next to the
settings (``settings.json``); rerunning with the same settings renders only the missing
chunks, with different settings it stops with an error. The chunks are summed in seed order
when all are there, so a render split over runs, or over the workers of ``--cluster``
(``validation.cluster``), is the same bit for bit. A finished render with the same settings
is not redone.

Command line::

    python -m validation.ground_truth SCENE.xml --spp 2048 --chunks 32 --variant full \\
        --res 256 --out out/gt
    python -m validation.ground_truth --all [--scenes STEM ...] [--cluster local:2]

``--all`` (re)builds the committed references of every scene of ``mitsuba_scenes/`` into
``validation/references/<stem>/``: volpath ``full`` and ``inscatter`` (``REFERENCE_SPP`` spp in
``REFERENCE_CHUNKS`` chunks), the four oracle images (``validation.oracle``: pixel centres,
and the antialiased box-filter average, each ``full`` and ``inscatter``), the follow-up renders
of ``REFERENCE_DIAGNOSTICS`` for three scenes, plus one ``<stem>.json`` per scene describing all
of them; see ``build_references``. Finished pieces
with the same settings are reused, so an interrupted ``--all`` continues where it stopped.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import sys
import tempfile
import time

import epi_scatter  # noqa: F401  (selects LLVM and the Mitsuba variant first)
import drjit as dr
import mitsuba as mi
import numpy as np

from epi_scatter.exr import read_exr, write_exr
from validation.cluster import HELP as CLUSTER_HELP, ClusterError, completed, connect
from validation.oracle import OracleSceneError, load_setup

VARIANTS = ("full", "inscatter")
INTEGRATORS = ("volpath", "volpathmis")
MAX_DEPTH = 2
HERE = os.path.dirname(os.path.abspath(__file__))
REFERENCE_ROOT = os.path.join(HERE, "references")
SCENE_DIR = os.path.join(os.path.dirname(HERE), "mitsuba_scenes")
REFERENCE_RES = 256
REFERENCE_SPP = 2048
REFERENCE_CHUNKS = 32
#: follow-up renders for the scenes whose per-pixel volpath Z-test is not valid at
#: REFERENCE_SPP (see reports/oracle_agreement.md): name -> (integrator, spp, crop)
#: chromatic_back: volpath samples distances with the pdf of one colour channel, so the blue
#:   estimate has unbounded weights (infinite variance); volpathmis (spectral MIS) does not.
#: dense, thin_haze: too few volpath events per pixel (binary transmittance at sigma_t d ~ 6;
#:   ~1 % of the camera rays scatter at all): 32x the samples in the central 64x64 window
#:   (thin_haze: and in the 64x64 window around the light, which is on screen).
#: gobo_spot: the per-pixel failures sit along the cone's silhouette, the floor line of the
#:   beams and next to the light (few volpath events per pixel, skewed chunk means, mean z > 0
#:   there): 16x the samples over the whole frame (as the crop (0, 0, 256): a render with
#:   the same integrator and no crop would take the reference's file names).
#: sun_room: beams from two windows in a dark room, few volpath events per pixel; its per-pixel
#:   failures cluster left of the centre (near the windows): 32x the samples in that window.
REFERENCE_DIAGNOSTICS = {
    "chromatic_back": {"volpathmis": ("volpathmis", 2048, None)},
    "dense": {"crop32x": ("volpath", 65536, (96, 96, 64))},
    "gobo_spot": {"frame16x": ("volpath", 32768, (0, 0, 256))},
    "sun_room": {"crop32x": ("volpath", 65536, (0, 96, 64))},
    "thin_haze": {"crop32x": ("volpath", 65536, (96, 96, 64)),
                  "light32x": ("volpath", 65536, (95, 0, 64))},   # the window around the light
}
#: oracle settings of the references: (name, render_oracle keyword arguments); "steps" is the
#: floor that ``reference_oracles`` raises for a sharp phase peak
REFERENCE_ORACLES = (
    ("px", {"steps": 4096, "subpixels": 1}),
    ("aa", {"steps": 512, "subpixels": 4, "surface_subpixels": 16, "refine": 4, "halo": "cell"}),
)
#: midpoints k of the oracle's gamma quadrature per HG peak width ``1 - |g|`` (rad) over a
#: range of pi: the midpoint rule's relative error on the peak is about 0.075 / k^2 at worst
#: (the peak cut by the range's end at 0.85 widths; ``tests/test_ground_truth.py``), 1.2e-3
#: at k = 8: in a pixel at the 99th percentile it adds 1.4e-6 to relMSE, < 1 % of the 2e-4
#: threshold (a shadow edge inside the peak adds a first-order error that the sub-pixel
#: average, not k, reduces)
PEAK_MIDPOINTS = 8
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


class GroundTruthError(ValueError):
    """Invalid ground-truth request (bad arguments, scene, or a mismatching partial state)."""


# ------------------------------------------------------------------------------------------------
# Scene preparation
# ------------------------------------------------------------------------------------------------

def volpath_integrator(kind: str = "volpath"):
    """``volpath`` (or ``volpathmis``) with ``max_depth = 2``, independent of the scene file."""
    if kind not in INTEGRATORS:
        raise GroundTruthError(f"integrator must be one of {', '.join(INTEGRATORS)}, got {kind!r}")
    return mi.load_dict({"type": kind, "max_depth": MAX_DEPTH})


def blacken_surfaces(scene: mi.Scene) -> int:
    """Set every BSDF reflectance of ``scene`` to 0 (in place); return how many were set.

    Raises ``GroundTruthError`` for a BSDF with a texture or without a constant reflectance
    (a ``null`` BSDF, the boundary of a bounded fog, has no surface and is left as it is).
    """
    params = mi.traverse(scene)
    keys = [k for k in params.keys() if k.endswith("reflectance.value")]
    textured = [k for k in params.keys() if ".bsdf." in f".{k}" and k.endswith(".data")]
    if textured:
        raise GroundTruthError(f"variant 'inscatter' needs constant reflectances; textured BSDF "
                               f"parameters: {', '.join(textured)}")
    for shape in scene.shapes():
        bsdf = shape.bsdf()
        if bsdf is None or bsdf.class_name() == "Null":    # a fog boundary: no surface
            continue
        bp = mi.traverse(bsdf)
        if not any(k.endswith("reflectance.value") for k in bp.keys()):
            raise GroundTruthError(
                f"variant 'inscatter': BSDF '{bsdf.id()}' ({bsdf.class_name()}) of shape "
                f"'{shape.id()}' has no constant reflectance to set to 0")
    for k in keys:
        params[k] = dr.zeros(type(params[k]), dr.width(params[k]))
    params.update()
    return len(keys)


def check_setup(setup) -> None:
    """The scene must have the box filter and a sensor medium (else volpath sees vacuum), or a
    fog bounded by a null shape (``validation.oracle.fog_bounds``)."""
    sensor = setup.scene.sensors()[0]
    rf = sensor.film().rfilter().class_name()
    if rf != "BoxFilter":
        raise GroundTruthError(f"{setup.source}: the film's reconstruction filter is {rf}; "
                               "pixel-to-pixel comparison needs <rfilter type=\"box\"/>")
    from validation.oracle import fog_bounds
    if setup.medium is None and fog_bounds(setup.scene, setup.source) is None:
        raise GroundTruthError(f"{setup.source}: the sensor has no medium (camera rays would see "
                               "vacuum) and no null shape bounds a fog; set <ref id=\"fog\" "
                               "name=\"medium\"/> in the sensor")


def file_sha256(path) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def stem_of(path) -> str:
    return os.path.splitext(os.path.basename(os.fspath(path)))[0]


def render_tag(stem, variant, integrator="volpath", crop=None) -> str:
    """File stem of one render: ``<stem>_<variant>[_<integrator>][_crop<x>_<y>_<size>]``."""
    tag = f"{stem}_{variant}"
    if integrator != "volpath":
        tag += f"_{integrator}"
    if crop is not None:
        tag += "_crop{}_{}_{}".format(*crop)
    return tag


def output_paths(out_dir, stem, variant, integrator="volpath", crop=None) -> dict:
    base = os.path.join(out_dir, render_tag(stem, variant, integrator, crop))
    return {"mean": base + "_mean.exr", "variance": base + "_variance.exr",
            "json": base + ".json", "partial": base + ".partial"}


# ------------------------------------------------------------------------------------------------
# Rendering
# ------------------------------------------------------------------------------------------------

def _settings(scene_path, spp, chunks, variant, res, integrator="volpath", crop=None) -> dict:
    s = {"scene": os.path.basename(scene_path), "scene_sha256": file_sha256(scene_path),
         "variant": variant, "spp": int(spp), "chunks": int(chunks),
         "spp_per_chunk": int(spp) // int(chunks), "resolution": [int(res), int(res)],
         "integrator": {"type": integrator, "max_depth": MAX_DEPTH}, "rfilter": "box",
         "mitsuba": mi.__version__, "drjit": dr.__version__, "mitsuba_variant": mi.variant()}
    if crop is not None:
        s["crop"] = [int(v) for v in crop]     # x0, y0, size: pixels [y0, y0+size) x [x0, x0+size)
    return s


def validate_request(scene_path, spp, chunks, variant, res, integrator="volpath", crop=None):
    """Check the arguments and load the scene; return the prepared ``SceneSetup``.

    ``crop = (x0, y0, size)`` renders only the film window ``[x0, x0+size) x [y0, y0+size)``.
    """
    if integrator not in INTEGRATORS:
        raise GroundTruthError(f"integrator must be one of {', '.join(INTEGRATORS)}, "
                               f"got {integrator!r}")
    if crop is not None:
        x0, y0, size = (int(v) for v in crop)
        if not (x0 >= 0 and y0 >= 0 and size >= 1 and x0 + size <= res and y0 + size <= res):
            raise GroundTruthError(f"crop {tuple(crop)} must lie inside the {res}x{res} film")
    if variant not in VARIANTS:
        raise GroundTruthError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    if not (isinstance(res, int) and res >= 1):
        raise GroundTruthError(f"res must be a positive integer, got {res!r}")
    if not (isinstance(chunks, int) and chunks >= 2):
        raise GroundTruthError(f"chunks must be an integer >= 2 (the variance needs two "
                               f"independent chunks), got {chunks!r}")
    if not (isinstance(spp, int) and spp >= chunks and spp % chunks == 0):
        raise GroundTruthError(f"spp must be a positive multiple of chunks ({chunks}), got {spp!r}")
    try:
        setup = load_setup(scene_path, res=res)
    except OracleSceneError as exc:
        raise GroundTruthError(str(exc)) from exc
    w, h = setup.camera.width, setup.camera.height
    if (w, h) != (res, res):
        raise GroundTruthError(f"{scene_path}: film is {w}x{h} with res={res}; the scene must "
                               "take its size from <default name=\"res\">")
    check_setup(setup)
    if variant == "inscatter":
        blacken_surfaces(setup.scene)
    if crop is not None:
        params = mi.traverse(setup.scene)     # through the scene, so that the sensor updates
        key = next(k for k in params.keys() if k.endswith("film.crop_offset"))[:-len("offset")]
        params[key + "offset"] = mi.ScalarPoint2u(x0, y0)
        params[key + "size"] = mi.ScalarVector2u(size, size)
        params.update()
    return setup


def _atomic_savez(path, **arrays):
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(suffix=".npz", dir=folder)
    os.close(fd)
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _atomic_json(path, obj):
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(suffix=".json", dir=folder)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=2)
            f.write("\n")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def chunk_path(partial_dir, k) -> str:
    return os.path.join(partial_dir, f"chunk_{k:05d}.npz")


def _open_partial(folder, settings) -> list[int]:
    """The chunk indices already in ``folder`` (created with ``settings.json`` if absent);
    ``GroundTruthError`` if it holds a render with other settings."""
    path = os.path.join(folder, "settings.json")
    if not os.path.isfile(path):
        os.makedirs(folder, exist_ok=True)
        _atomic_json(path, settings)
        return []
    with open(path) as f:
        saved = json.load(f)
    if saved != settings:
        diff = {k: (saved.get(k), settings.get(k)) for k in set(saved) | set(settings)
                if saved.get(k) != settings.get(k)}
        raise GroundTruthError(
            f"{folder} holds a render with other settings ({'; '.join(f'{k}: saved {a!r}, now {b!r}' for k, (a, b) in sorted(diff.items()))}); "
            "rerun with the saved settings to continue it, or delete the folder to start over")
    return [k for k in range(settings["chunks"]) if os.path.isfile(chunk_path(folder, k))]


_SETUP: dict = {}     # this process's last prepared scene: {"key": ..., "setup", "integrator"}


def _prepared(task: dict):
    """``(setup, integrator)`` of ``task`` (``validate_request``), kept for the next chunk of
    the same render; the scene file must hash to ``task["scene_sha256"]``."""
    key = tuple((k, str(task[k])) for k in ("scene", "scene_sha256", "spp", "chunks",
                                             "variant", "res", "integrator", "crop"))
    if _SETUP.get("key") != key:
        _SETUP.clear()
        setup = validate_request(task["scene"], task["spp"], task["chunks"], task["variant"],
                                 task["res"], task["integrator"], task["crop"])
        if file_sha256(task["scene"]) != task["scene_sha256"]:
            raise GroundTruthError(f"{task['scene']}: the file here differs from the one the "
                                   "run was planned with (sha256); every worker must see the "
                                   "same scene files")
        _SETUP.update(key=key, setup=setup, integrator=volpath_integrator(task["integrator"]))
    return _SETUP["setup"], _SETUP["integrator"]


def render_chunk(task: dict) -> dict:
    """One chunk: ``mi.render`` of ``task`` (scene path and hash, spp, chunks, variant, res,
    integrator, crop) at ``spp / chunks`` samples with ``seed``; {"image": float32 HxWx3,
    "seconds": its render time}."""
    setup, integ = _prepared(task)
    t0 = time.perf_counter()
    img = mi.render(setup.scene, integrator=integ, spp=task["spp"] // task["chunks"],
                    seed=task["seed"])
    image = np.array(img, dtype=np.float32)[..., :3]
    return {"image": image, "seconds": time.perf_counter() - t0}


def render_ground_truth(scene_path, spp: int, chunks: int, variant: str = "full",
                        res: int = 256, out_dir: str = ".", progress: bool = True,
                        force: bool = False, max_chunks: int | None = None,
                        integrator: str = "volpath", crop=None, cluster=None) -> dict | None:
    """Render (or continue, or reuse) one volpath ground truth; return its metadata dict.

    One task per missing chunk (``render_chunk``), in this process or on ``cluster`` (a
    ``validation.cluster.Connection``); each chunk is written to ``<tag>.partial/`` as soon
    as it is back, and the chunks are summed in seed order at the end, so the result is the
    same bit for bit however and wherever they were rendered. ``max_chunks``: render at most
    that many chunks in this call; if the render is then not finished, return ``None`` (a
    later call continues).
    """
    scene_path = os.fspath(scene_path)
    task = {"scene": scene_path, "spp": spp, "chunks": chunks, "variant": variant, "res": res,
            "integrator": integrator, "crop": None if crop is None else [int(v) for v in crop],
            "scene_sha256": file_sha256(scene_path) if os.path.isfile(scene_path) else None}
    _prepared(task)                      # the request is checked here, before any task runs
    settings = _settings(scene_path, spp, chunks, variant, res, integrator, crop)
    os.makedirs(out_dir, exist_ok=True)
    paths = output_paths(out_dir, stem_of(scene_path), variant, integrator, crop)
    if not force and all(os.path.isfile(paths[k]) for k in ("mean", "variance", "json")):
        with open(paths["json"]) as f:
            meta = json.load(f)
        if meta.get("settings") == settings:
            return meta
    done = _open_partial(paths["partial"], settings)
    todo = [k for k in range(chunks) if k not in done][:max_chunks]
    tasks = [dict(task, seed=k) for k in todo]
    for i, out, _ in completed(render_chunk, tasks, cluster,
                               labels=[f"{scene_path} {variant} chunk {k}" for k in todo],
                               desc=f"{integrator} {stem_of(scene_path)} {variant}",
                               unit="chunk", progress=progress):
        _atomic_savez(chunk_path(paths["partial"], todo[i]), **out)
    if len(done) + len(todo) < chunks:
        return None
    h = w = res if crop is None else int(crop[2])
    s, sq = np.zeros((h, w, 3)), np.zeros((h, w, 3))
    chunk_mean_rgb, seconds = np.zeros((chunks, 3)), 0.0
    for k in range(chunks):                          # in seed order: the same sums every time
        with np.load(chunk_path(paths["partial"], k)) as z:
            arr = z["image"].astype(np.float64)
            seconds += float(z["seconds"])
        s += arr
        sq += arr * arr
        chunk_mean_rgb[k] = arr.reshape(-1, 3).mean(0)
    mean, var = finish(s, sq, chunks)
    meta = {"settings": settings, "seeds": list(range(chunks)),
            "seconds": round(seconds, 3),
            "chunk_mean_rgb": np.round(chunk_mean_rgb, 9).tolist(),
            "noise": noise_summary(mean, var),
            "files": {k: os.path.basename(paths[k]) for k in ("mean", "variance")}}
    header = {"stem": stem_of(scene_path), "variant": variant, "spp": spp, "chunks": chunks,
              "integrator": integrator, "crop": "none" if crop is None else str(list(crop))}
    write_exr(paths["mean"], mean, quantity="mean", **header)
    write_exr(paths["variance"], var, quantity="variance of the mean", **header)
    _atomic_json(paths["json"], meta)
    shutil.rmtree(paths["partial"])
    return meta


def finish(s, sq, k):
    """Mean and variance of the mean from the sums of ``k`` chunk means (float64)."""
    mean = s / k
    var = np.maximum(sq - k * mean * mean, 0.0) / (k - 1) / k
    return mean, var


def noise_summary(mean, var) -> dict:
    """Median (and 90th percentile) relative standard error over pixels with mean > 0."""
    lum = np.asarray(mean) @ LUMINANCE
    se = np.sqrt(np.asarray(var)) @ LUMINANCE    # upper bound (channels fully correlated)
    pos = lum > 0
    rel = se[pos] / lum[pos]
    return {"median_rel_std_error": float(np.median(rel)) if rel.size else None,
            "p90_rel_std_error": float(np.percentile(rel, 90)) if rel.size else None,
            "pixels_zero_variance": int(np.count_nonzero(np.all(np.asarray(var) == 0, -1))),
            "what": "luminance standard error of the mean / mean luminance, per pixel; "
                    "std error bounded by sum_c w_c sqrt(var_c)"}


def load_ground_truth(out_dir, stem, variant, integrator="volpath", crop=None):
    """``(mean, variance, meta)`` of a finished render (float32 images as stored)."""
    paths = output_paths(out_dir, stem, variant, integrator, crop)
    with open(paths["json"]) as f:
        meta = json.load(f)
    return read_exr(paths["mean"]), read_exr(paths["variance"]), meta


# ------------------------------------------------------------------------------------------------
# The committed references
# ------------------------------------------------------------------------------------------------

def peak_steps(g: float, floor: int) -> int:
    """Quadrature steps for HG asymmetry ``g``: the power of two
    ``>= PEAK_MIDPOINTS pi / (1 - |g|)``, and at least ``floor``. The gamma quadrature spans
    ``theta = beta + gamma`` over at most pi rad (``validation.oracle``), so its spacing is
    ``<= pi / steps`` and the phase peak, about ``1 - |g|`` rad wide, holds at least
    ``PEAK_MIDPOINTS`` midpoints."""
    need = PEAK_MIDPOINTS * math.pi / (1.0 - abs(float(g)))
    return max(int(floor), 1 << max(0, math.ceil(math.log2(need))))


def reference_oracles(setup) -> list[tuple[str, dict]]:
    """``REFERENCE_ORACLES`` for the scene of ``setup`` (``validation.oracle.load_setup``):
    each ``steps`` raised to ``peak_steps`` of the fog's HG ``g`` (the sensor's medium, or the
    interior of the null shape that bounds the fog)."""
    from validation.oracle import fog_bounds
    bounds = fog_bounds(setup.scene, setup.source)
    med = setup.medium if bounds is None else bounds.medium
    g = 0.0 if med is None else med.g
    return [(kind, dict(kw, steps=peak_steps(g, kw["steps"]))) for kind, kw in REFERENCE_ORACLES]


def reference_stems(scene_dir=SCENE_DIR) -> list[str]:
    return sorted(stem_of(f) for f in os.listdir(scene_dir) if f.endswith(".xml"))


def oracle_path(out_dir, stem, kind, term) -> str:
    return os.path.join(out_dir, f"{stem}_oracle_{kind}_{term}.exr")


def build_references(stems=None, spp=REFERENCE_SPP, chunks=REFERENCE_CHUNKS, res=REFERENCE_RES,
                     progress=True, force=False, out_root=REFERENCE_ROOT,
                     scene_dir=SCENE_DIR, cluster=None) -> None:
    """Render volpath (full, inscatter) and the oracles of ``stems`` (default: all scenes).

    Layout of ``out_root/<stem>/``: ``<stem>_{full,inscatter}_{mean,variance}.exr`` and
    ``<stem>_{full,inscatter}.json`` (volpath), ``<stem>_oracle_{px,aa}_{full,inscatter}.exr``
    (oracle, ``REFERENCE_ORACLES`` with the steps of ``reference_oracles``), the follow-up renders of ``REFERENCE_DIAGNOSTICS``
    (``render_tag`` names, e.g. ``dense_full_crop96_96_64_mean.exr``) and ``<stem>.json``
    (everything: scene hash, volpath metadata, diagnostics, oracle settings and timings).
    ``cluster``: the volpath chunks on it (``render_ground_truth``); the oracles here.
    """
    from validation.oracle import mitsuba_shadow_epsilon, render_oracle

    all_stems = reference_stems(scene_dir)
    stems = all_stems if not stems else list(stems)
    unknown = sorted(set(stems) - set(all_stems))
    if unknown:
        raise GroundTruthError(f"unknown scene(s) {', '.join(unknown)}; known: "
                               f"{', '.join(all_stems)}")
    for stem in stems:
        path = os.path.join(scene_dir, stem + ".xml")
        out = os.path.join(out_root, stem)
        index_path = os.path.join(out, stem + ".json")
        index = {}
        if os.path.isfile(index_path):
            with open(index_path) as f:
                index = json.load(f)
        volpath = {v: render_ground_truth(path, spp, chunks, v, res, out, progress, force,
                                          cluster=cluster) for v in VARIANTS}
        diagnostics = {}
        for name, (integ, d_spp, crop) in REFERENCE_DIAGNOSTICS.get(stem, {}).items():
            diagnostics[name] = {v: render_ground_truth(path, d_spp, chunks, v, res, out,
                                                        progress, force, integrator=integ,
                                                        crop=crop, cluster=cluster)
                                    for v in VARIANTS}
        sha = file_sha256(path)
        oracles = {}
        setup = load_setup(path, res=res)
        for kind, kw in reference_oracles(setup):
            old = index.get("oracle", {}).get(kind)
            settings = dict(kw, shadow_epsilon=mitsuba_shadow_epsilon(), resolution=[res, res],
                            scene_sha256=sha)
            files = [oracle_path(out, stem, kind, t) for t in VARIANTS]
            if (not force and old and old.get("settings") == settings
                    and all(os.path.isfile(f) for f in files)):
                oracles[kind] = old
                continue
            img = render_oracle(setup, progress=progress, **kw)
            for term, f in zip(VARIANTS, files):
                write_exr(f, img.full if term == "full" else img.inscatter, stem=stem,
                          quantity=f"oracle {kind} {term}", **{k: str(v) for k, v in kw.items()})
            oracles[kind] = {"settings": settings, "seconds": round(img.seconds, 3),
                             "refined_pixels": img.refined_pixels,
                             "files": {t: os.path.basename(f) for t, f in zip(VARIANTS, files)}}
        index = {"scene": stem, "scene_file": f"mitsuba_scenes/{stem}.xml", "scene_sha256": sha,
                 "resolution": [res, res],
                 "volpath": volpath, "oracle": oracles, "diagnostics": diagnostics,
                 "reproduce": f"python -m validation.ground_truth --all --scenes {stem}"}
        _atomic_json(index_path, index)


# ------------------------------------------------------------------------------------------------
# Command line
# ------------------------------------------------------------------------------------------------

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m validation.ground_truth",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("scene", nargs="?", help="Mitsuba scene XML")
    ap.add_argument("--all", action="store_true",
                    help="build every committed reference (validation.references layout)")
    ap.add_argument("--spp", type=int, help="samples per pixel in total (multiple of --chunks)")
    ap.add_argument("--chunks", type=int, help="independent renders (seed = chunk index), >= 2")
    ap.add_argument("--variant", choices=VARIANTS, default="full")
    ap.add_argument("--res", type=int, default=256, help="film width = height (default 256)")
    ap.add_argument("--out", help="output folder")
    ap.add_argument("--force", action="store_true", help="re-render even if finished")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--integrator", choices=INTEGRATORS, default="volpath",
                    help="volpathmis: spectral MIS, for chromatic media (default volpath)")
    ap.add_argument("--crop", type=int, nargs=3, metavar=("X0", "Y0", "SIZE"),
                    help="render only the film window [X0, X0+SIZE) x [Y0, Y0+SIZE)")
    ap.add_argument("--max-chunks", type=int, help="render at most this many chunks now "
                    "(the rest later: the state is kept in the .partial.npz)")
    ap.add_argument("--scenes", nargs="*", help="with --all: only these stems")
    ap.add_argument("--cluster", help=CLUSTER_HELP + " (one task per chunk)")
    args = ap.parse_args(argv)
    if args.all and args.scene:
        ap.error("give either SCENE or --all, not both")
    if not args.all:
        if not args.scene:
            ap.error("SCENE is required (or --all)")
        for name in ("spp", "chunks", "out"):
            if getattr(args, name) is None:
                ap.error(f"--{name} is required")
    try:
        with connect(args.cluster) as cluster:
            if args.all:
                kw = {k: getattr(args, k) for k in ("spp", "chunks")
                      if getattr(args, k) is not None}
                build_references(stems=args.scenes, res=args.res, progress=not args.quiet,
                                 force=args.force, out_root=args.out or REFERENCE_ROOT,
                                 cluster=cluster, **kw)
                return 0
            meta = render_ground_truth(args.scene, args.spp, args.chunks, args.variant,
                                       args.res, args.out, progress=not args.quiet,
                                       force=args.force, max_chunks=args.max_chunks,
                                       integrator=args.integrator, crop=args.crop,
                                       cluster=cluster)
    except (GroundTruthError, ClusterError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if meta is None:
        print(f"{args.scene} {args.variant}: partial, rerun the same command to continue")
        return 0
    n = meta["noise"]["median_rel_std_error"]
    print(f"{meta['settings']['scene']} {args.variant}: {meta['settings']['spp']} spp in "
          f"{meta['seconds']:.1f} s, median relative std. error "
          f"{'n/a' if n is None else f'{n:.4f}'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
