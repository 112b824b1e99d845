"""Statistical agreement of the antialiased oracle with Mitsuba volpath (docs/design.md §5).

For every scene with committed references (``validation/references/<stem>/``, built by
``python -m validation.ground_truth --all``) and both variants (``full``, ``inscatter``) this
compares the antialiased oracle image (``aa``: box-filter pixel average, see
``validation.oracle``) with volpath's mean, using volpath's per-pixel variance of the mean:

* **Z-test pass rate** (``validation.metrics``, ``z = 3``, per channel element) over all
  elements except two precisely defined sets, both counted in the report:

  - the **light core**: pixels whose centre ray passes within ``CORE_RADIUS_PX`` pixel widths
    of a light, i.e. ``beta < CORE_RADIUS_PX * fov_x / W`` (``beta`` = angle between the
    pixel-centre ray and the direction to the light, ``fov_x / W`` the angular width of a pixel
    at the image centre); with several lights, the union of their cores (``beta`` to the
    nearest light; positions read from the Mitsuba emitters, ``oracle.scene_lights``). There
    the in-scatter is singular (``1 / sin beta``), volpath's free-flight distance sampling
    rarely lands near the light, so the estimator is heavy-tailed and its sample variance is
    not a usable error bar (a directional light has no core: its in-scatter is bounded);
  - **zero-variance elements**: volpath's sample variance is exactly 0 (all chunks equal,
    usually all 0: no sample found light, e.g. outside a spot cone or at a dense medium's
    exp(-30) attenuation); a Z-test cannot judge them. The report gives the oracle's largest
    value there, relative to the 99th percentile of the reference, so nothing hides there.

* **mean-luminance bias** (``metrics.bias_percent``) of the oracle against volpath, over all
  pixels and outside the light core, with the 1-sigma noise of volpath's mean luminance
  (an upper bound: channels treated as fully correlated).

``python -m validation.agreement`` writes ``reports/oracle_agreement.md`` and
``reports/oracle_agreement.json`` from the committed references (no rendering).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

import epi_scatter  # noqa: F401  (LLVM + variant before mitsuba)
import mitsuba as mi
import numpy as np

from epi_scatter.exr import read_exr
from validation import metrics
from validation.ground_truth import (REFERENCE_ROOT, SCENE_DIR, VARIANTS, load_ground_truth,
                                     oracle_path)
from validation.oracle import camera_rays, load_setup, scene_lights

CORE_RADIUS_PX = 4.0
Z = 3.0
#: edge (pixels) of the blocks of the block-level Z-test
BLOCK = 8
#: rings of angular distance to the light, in pixel widths, for the failure-rate breakdown
RINGS = ((0, 4), (4, 8), (8, 16), (16, 32), (32, 64), (64, math.inf))
#: a scene passes when every variant's Z-test pass rate reaches this
PASS_RATE_MIN = 0.99
#: relative precision of a single-precision render, the floor of volpath's standard error
#: (``rounded_variance``)
F32_REL = 1e-6
#: explanations printed under the report (what was found while building it)
NOTES = (
    "## Notes",
    "",
    "- **Mitsuba convention found on the way: the shadow-ray epsilon.** Mitsuba's shadow rays "
    "(`spawn_ray_to`) stop `ShadowEpsilon = 8.94e-4` (relative) short of the light and volpath "
    "estimates the transmittance over that shortened segment only, i.e. "
    "`exp(-sigma_t d (1 - 8.94e-4))`. The physical oracle was darker than volpath by "
    "`sigma_t d * 8.9e-4` (0.25 % in the red channel of chromatic_back; on one ray with "
    "sigma_t = 2 at distance 1 from a point light -0.26 %, z = -7.5). The oracle follows "
    "Mitsuba by default (`render_oracle(shadow_epsilon=None)`, recorded in the reference "
    "metadata); `shadow_epsilon=0` gives the physical integral of docs/design.md §2. Everything else "
    "(HG sign, spot falloff linear in the angle, near/far clip, pixel mapping, box filter) "
    "agreed as implemented.",
    "- **Oracle bug found on the way: edges between the sub-samples.** In thin_haze's window "
    "around the light a whole image row (the bottom faces of the lattice slats, seen from "
    "below) had an in-scatter of 0 in the oracle and 0.035 +- 0.007 in volpath: the slat's "
    "edge runs along the pixel row, 3 % of the pixel height from its border, so no sub-sample "
    "of the regular 4x4 grid saw the lit part and the pixel's sub-samples gave no hint of an "
    "edge; a regular 16x16 refinement would still have been off by half a sub-row. Fixed: "
    "pixels whose neighbours their sub-sample planes do not predict are refined too, and the "
    "refinement uses a Fibonacci lattice (233 points for the in-scatter, 4181 for the surface "
    "term) whose rows and columns are all distinct.",
    "- **chromatic_back** (RGB sigma_t = 0.5, 0.25, 0.1): volpath samples free-flight "
    "distances with the pdf of one randomly chosen channel and weights the others by "
    "`tr_c / pdf_channel` (Mitsuba's documentation: volpath \"does not implement good sampling "
    "strategies\" for spectrally varying extinction). For blue the weight of a red-sampled path "
    "grows like `exp((sigma_r - sigma_b) t)`; its second moment `~ exp((sigma_r - 2 sigma_b) t)` "
    "diverges along long rays, so the blue variance is infinite and its sample variance a "
    "useless error bar: the per-pixel failures are in blue (R and G fail at the Student-t rate), "
    "and 16x more volpath samples in a window did not change that (blue still 2.9 %). The "
    "image-mean bias is zero within its noise. Follow-up: Mitsuba's `volpathmis` (spectral MIS, "
    "bounded weights; same max_depth = 2 estimand) at the same 2048 spp.",
    "- **dense** (sigma_t D = 6): volpath's transmittance estimate in a homogeneous medium is "
    "binary (delta tracking: 1 or 0), so only ~exp(-sigma_t d) of the light samples carry any "
    "light; with a median relative standard error of ~0.35 per pixel at 2048 spp a pixel sees "
    "only ~10 contributing events and its chunk means are far from Gaussian (Poisson-like: the "
    "t statistic is skewed, mean z > 0). Follow-up: 32x the samples (65536 spp) in the central "
    "64x64 window.",
    "- **thin_haze** (sigma_t D = 0.085, spot in view): a camera sample contributes in-scatter "
    "only if its free-flight distance (mean 1 / sigma_t = 100 units) falls in the short lit "
    "part of its ray (a few units; near the light a tiny segment around the closest approach), "
    "so again a pixel sees only a handful of events (many pixels next to the light see none: "
    "the zero-variance elements with large oracle values). Follow-up as for dense, plus the "
    "64x64 window around the light.",
    "- **light core**: the in-scatter is singular at the light (`1 / sin beta`) and volpath's "
    "estimate there is the heaviest-tailed of all; the core radius is fixed "
    f"({CORE_RADIUS_PX:g} pixel widths) for every scene, and the failure rate by distance shows "
    "the scenes without the follow-up at the Student-t rate already just outside it.",
    "- **several lights, textured spot, projector** (two_lights, gobo_spot, projector_slide): "
    "the oracle sums over every emitter of the Mitsuba scene and takes each light's value "
    "(falloff, texture, projector mapping) from the emitter's own `sample_direction`, so the "
    "texture lookup is Mitsuba's; the light core is the union of the lights' cores. "
    "gobo_spot's per-pixel failures at 2048 spp lie along the cone's silhouette, the floor line "
    "of the beams and next to the light (see the failure rate by distance), most of them with "
    "z > 0 (`failed_positive_fraction` in the JSON), where volpath sees few events per pixel: "
    "the skewed chunk means of dense and thin_haze again; the block test passes and the bias "
    "is zero within its noise. Follow-up: 16x the samples (32768 spp) over the whole frame "
    "(rendered as the crop (0, 0, 256), so that it keeps its own file names). "
    "projector_slide's large `zero-var max` is a pixel on the frustum's upper edge next to the "
    "projector where none of volpath's 2048 samples scattered.",
    "- **fog_box_inside** (the fog bounded by a null cube, camera outside, light inside): the "
    "oracle integrates the in-scatter over the inside part of each camera ray and attenuates "
    "every path over its inside parts only (`oracle.fog_bounds`); the zero-variance elements "
    "are the pixels whose rays miss the box and the lit surfaces (black in both). Its "
    "outside-core bias is about 2 sigma below zero in both variants (see the table; the two "
    "are correlated, the in-scatter dominates both); among 26 rows a deviation of that size is "
    "not unusual, and it was not investigated further. The "
    "boundary alone, at sigma_t -> 0, changes nothing in volpath "
    "(`tests/test_ground_truth.py::test_null_fog_boundary_alone_changes_nothing`).",
    "- **fog_box_window** (the same bounded fog lit from outside: a spot behind a wall shines "
    "in through a slatted window): the oracle takes the light path's attenuation over its "
    "inside part only, from the ray's entry into the box; most elements are zero-variance "
    "(black in both: the pixels whose rays miss the sheets of light, the unlit floor and "
    "wall, the vacuum), so only about 40000 (full) and 31000 (in-scatter) are tested, none in "
    "a light core (the spot is off screen). The failures are scattered over the sheets, "
    "somewhat more often next to a black pixel (28 % of the in-scatter failures, 12 % of the "
    "tested pixels), mostly with z > 0 (`failed_positive_fraction`: few volpath events per "
    "pixel at an edge, as in gobo_spot); the bias is zero within its noise. The boundary "
    "alone, at sigma_t -> 0, changes nothing in volpath here either "
    "(`test_null_fog_boundary_alone_changes_nothing` takes both bounded-fog scenes).",
    "- **the sun** (sun_forest, sun_room, sun_behind: a `directional` emitter in fog bounded "
    "by a null cube; the camera inside the fog in sun_forest and sun_room, outside in "
    "sun_behind): the oracle integrates the sun along t over the inside part of each camera "
    "ray, takes the irradiance and the far end of the shadow rays (`2 max(R, |x - c|)`) from "
    "the emitter's own `sample_direction` and attenuates over the sun ray's inside length. A "
    "sunlit flat surface seen through vacuum gives every volpath sample of a pixel the same "
    "value but for float32 rounding (relative standard error ~5e-9 against ~2e-7 differences "
    "from the float64 oracle), so a variance above 0 is floored at `(1e-6 mean)^2` "
    "(`rounded_variance`; no other scene's row changes). sun_behind's full image still has "
    "a few pixels on the slats' edges with |z| in the hundreds (std z 113): none of "
    "volpath's 2048 "
    "samples hit a sliver of a few 0.1 % of the pixel that the oracle integrates (a 4096-spp "
    "render of one of them lies between the two); its zero-variance elements are mostly "
    "that sunlit floor (zero-var max 1.0: not judged). sun_room's beams in a dark room leave few "
    "volpath events per pixel (median relative s.e. 0.13 in-scatter; failures mostly z > 0, "
    "clustered left of the centre, near the windows): follow-up 32x the samples there. With "
    "sigma_t -> 0 the boundary alone changes nothing in volpath in the sun scenes either "
    "(`test_null_fog_boundary_alone_changes_nothing`).",
    "- **zero-variance elements** (spot_window, thin_haze, a few in dense) are mostly pixels "
    "outside the spot cone, black in volpath and in the oracle; the large `zero-var max` "
    "values of thin_haze are pixels next to the light with no volpath event at 2048 spp, "
    "tested by its `light32x` follow-up. The block test keeps zero-variance pixels.",
)
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])
REPORT_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "reports")


def pixel_beta(setup) -> np.ndarray:
    """Angle (radians) between each pixel-centre camera ray and the direction to the nearest
    light (every point-like emitter of ``setup.scene``, see ``oracle.scene_lights``); +inf
    everywhere for a scene without them (a directional light has no core)."""
    W, H = setup.camera.width, setup.camera.height
    n = W * H
    ray = camera_rays(setup, np.arange(n), np.full(n, 0.5), np.full(n, 0.5))
    o = np.array(ray.o, dtype=np.float64).reshape(3, -1).T
    d = np.array(ray.d, dtype=np.float64).reshape(3, -1).T
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    beta = np.full(n, np.inf)
    for light in scene_lights(setup.scene):
        if light.position is None:          # the sun: a bounded in-scatter, no core
            continue
        to_l = light.position[None, :] - o
        to_l = to_l / np.linalg.norm(to_l, axis=1, keepdims=True)
        b = np.arctan2(np.linalg.norm(np.cross(d, to_l), axis=1), np.sum(d * to_l, 1))
        beta = np.minimum(beta, b)
    return beta.reshape(H, W)


def beta_in_pixels(setup) -> np.ndarray:
    """``pixel_beta`` in units of the angular width of a pixel at the image centre."""
    return pixel_beta(setup) / (math.radians(setup.camera.fov_x) / setup.camera.width)


def light_core_mask(setup, radius_px: float = CORE_RADIUS_PX) -> np.ndarray:
    """HxW bool, True for light-core pixels (see module docstring)."""
    return beta_in_pixels(setup) < radius_px


def block_means(img, b: int, reduce="mean"):
    """``b x b`` block means (or sums) of an HxWxC image, cropped to whole blocks."""
    img = np.asarray(img, np.float64)
    H, W = (img.shape[0] // b) * b, (img.shape[1] // b) * b
    x = img[:H, :W].reshape(H // b, b, W // b, b, *img.shape[2:])
    return x.sum((1, 3)) if reduce == "sum" else x.mean((1, 3))


def rounded_variance(mean, var):
    """``var + (F32_REL mean)^2`` where ``var > 0``: volpath's variance of the mean with the
    floor of float32 rounding. A pixel whose samples all take the same value but for rounding
    (a flat surface in constant sunlight, camera in vacuum) has a sample variance of ~1e-16 of
    its value, against differences of ~2e-7 from the float64 oracle (measured in sun_room and
    sun_behind), where a Z-test would judge the rounding. A variance of exactly 0 stays 0 (no
    sample varied: not judged, see ``compare``)."""
    mean, var = np.asarray(mean, np.float64), np.asarray(var, np.float64)
    return np.where(var > 0, var + (F32_REL * mean) ** 2, 0.0)


def compare(ref_mean, ref_var, test, core, beta_px=None, block=BLOCK) -> dict:
    """Z-test and bias of ``test`` against a Monte Carlo reference (mean, variance of mean;
    floored at float32 rounding, ``rounded_variance``).

    ``beta_px``: the pixels' angular distance to the light in pixel widths (for the failure
    rates by distance in ``rings``); ``block``: edge of the blocks of the block-level Z-test.
    """
    ref_mean = np.asarray(ref_mean, np.float64)
    ref_var = rounded_variance(ref_mean, ref_var)
    test = np.asarray(test, np.float64)
    core3 = np.broadcast_to(core[..., None], ref_mean.shape)
    zero_var = (ref_var == 0) & ~core3
    excluded = core3 | zero_var
    tested = int(np.count_nonzero(~excluded))
    rate = metrics.compute("ztest_pass_rate", ref_mean, test, reference_variance=ref_var,
                           mask=excluded, z=Z) if tested else float("nan")
    diff = test - ref_mean
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(ref_var > 0, diff / np.sqrt(ref_var), 0.0)
    zt = z[~excluded]
    scale = metrics.reference_scale(ref_mean)
    keep = ~core
    lum_r, lum_t = ref_mean @ LUMINANCE, test @ LUMINANCE
    se = np.sqrt(ref_var) @ LUMINANCE
    out = {
        "ztest_pass_rate": rate,
        "elements_tested": tested,
        "elements_failed": int(np.count_nonzero(np.abs(zt) > Z)),
        "failed_positive_fraction": (float(np.mean(zt[np.abs(zt) > Z] > 0))
                                     if np.any(np.abs(zt) > Z) else None),
        "core_pixels": int(np.count_nonzero(core)),
        "zero_variance_elements": int(np.count_nonzero(zero_var)),
        "zero_variance_max_test_over_scale": (float(np.max(np.abs(test[zero_var])) / scale)
                                             if np.any(zero_var) and scale > 0 else 0.0),
        "mean_z": float(np.mean(zt)) if zt.size else float("nan"),
        "std_z": float(np.std(zt)) if zt.size else float("nan"),
        "max_abs_z": float(np.max(np.abs(zt))) if zt.size else float("nan"),
        "bias_percent": metrics.compute("bias_percent", ref_mean, test),
        "bias_percent_sigma": 100 * float(np.sqrt(np.sum(se ** 2))) / float(np.sum(lum_r)),
        "bias_percent_outside_core": 100 * (float(np.sum(lum_t[keep]))
                                            / float(np.sum(lum_r[keep])) - 1),
        "bias_percent_outside_core_sigma": 100 * float(np.sqrt(np.sum(se[keep] ** 2)))
                                           / float(np.sum(lum_r[keep])),
    }
    # block-level Z-test: b x b block means, variance of a block mean = sum of variances / b^4
    # (pixels are independent); blocks touching the light core are left out
    mb, tb = block_means(ref_mean, block), block_means(test, block)
    vb = block_means(ref_var, block, "sum") / block ** 4
    core_b = np.broadcast_to(block_means(core[..., None], block, "sum") > 0, mb.shape)
    excl_b = core_b | (vb == 0)
    zb = np.where(vb > 0, (tb - mb) / np.sqrt(np.where(vb > 0, vb, 1.0)), 0.0)[~excl_b]
    out.update({
        "block_size": block,
        "block_elements_tested": int(zb.size),
        "block_ztest_pass_rate": metrics.compute(
            "ztest_pass_rate", mb, tb, reference_variance=vb, mask=excl_b, z=Z)
        if zb.size else float("nan"),
        "block_mean_z": float(np.mean(zb)) if zb.size else float("nan"),
        "block_std_z": float(np.std(zb)) if zb.size else float("nan"),
    })
    if beta_px is not None:
        rings = {}
        b3 = np.broadcast_to(beta_px[..., None], ref_mean.shape)
        for lo, hi in RINGS:
            sel = (~excluded) & (b3 >= lo) & (b3 < hi)
            n = int(np.count_nonzero(sel))
            rings[f"{lo:g}-{hi:g}"] = {
                "elements": n,
                "fail_rate": float(np.mean(np.abs(z[sel]) > Z)) if n else None}
        out["fail_rate_by_distance_px"] = rings
    return out


def scene_agreement(stem, root=REFERENCE_ROOT, scene_dir=SCENE_DIR,
                    radius_px=CORE_RADIUS_PX, oracle_kind="aa") -> dict:
    """Agreement of one scene's committed references, per variant."""
    out_dir = os.path.join(root, stem)
    with open(os.path.join(out_dir, stem + ".json")) as f:
        index = json.load(f)
    res = index["resolution"][0]
    setup = load_setup(os.path.join(scene_dir, stem + ".xml"), res=res)
    beta_px = beta_in_pixels(setup)
    core = beta_px < radius_px
    result = {"scene": stem, "resolution": index["resolution"],
              "oracle": index["oracle"][oracle_kind]["settings"],
              "core_radius_px": radius_px, "variants": {}}
    for v in VARIANTS:
        mean, var, meta = load_ground_truth(out_dir, stem, v)
        test = read_exr(oracle_path(out_dir, stem, oracle_kind, v))
        r = compare(mean, var, test, core, beta_px)
        r.update(_reference_info(meta))
        result["variants"][v] = r
    result["passed_per_pixel"] = all(r["ztest_pass_rate"] >= PASS_RATE_MIN
                                     for r in result["variants"].values())
    result["diagnostics"] = {}
    for name, per_variant in index.get("diagnostics", {}).items():
        result["diagnostics"][name] = {}
        for v, meta in per_variant.items():
            integ = meta["settings"]["integrator"]["type"]
            crop = meta["settings"].get("crop")
            win = (slice(None), slice(None)) if crop is None else (
                slice(crop[1], crop[1] + crop[2]), slice(crop[0], crop[0] + crop[2]))
            mean, var, _ = load_ground_truth(out_dir, stem, v, integ, crop)
            test = read_exr(oracle_path(out_dir, stem, oracle_kind, v))[win]
            r = compare(mean, var, test, core[win], beta_px[win])
            r.update(_reference_info(meta))
            result["diagnostics"][name][v] = r
    diag_ok = [all(r["ztest_pass_rate"] >= PASS_RATE_MIN for r in d.values())
               for d in result["diagnostics"].values()]
    result["passed_follow_up"] = all(diag_ok) if diag_ok else None
    result["passed"] = result["passed_per_pixel"] or bool(diag_ok and all(diag_ok))
    result["verdict"] = ("pass" if result["passed_per_pixel"] else
                         "pass (follow-up)" if result["passed"] else "FAIL")
    return result


def _reference_info(meta) -> dict:
    s = meta["settings"]
    return {"volpath_spp": s["spp"], "volpath_chunks": s["chunks"],
            "integrator": s["integrator"]["type"], "crop": s.get("crop"),
            "volpath_median_rel_std_error": meta["noise"]["median_rel_std_error"]}


def _markdown(results, notes=()) -> str:
    lines = [
        "# Oracle vs Mitsuba volpath: statistical agreement",
        "",
        "Generated by `python -m validation.agreement` from the committed references in "
        "`validation/references/` (rebuilt by `python -m validation.ground_truth --all`).",
        "",
        "Test image: the antialiased oracle (`aa`: box-filter pixel average). Reference: volpath "
        "`max_depth = 2`, mean of independent chunks (seed = chunk index); Z-test with volpath's "
        f"variance of the mean, z = {Z:g}, per channel element. With K chunks the statistic is "
        "Student-t with K - 1 degrees of freedom, so a correct oracle passes "
        "P(|t_31| < 3) = 0.9947 of the elements for K = 32 (0.9973 for Gaussian noise). "
        f"Excluded from the per-pixel test: the **light core** (pixels whose centre ray passes "
        f"within {CORE_RADIUS_PX:g} pixel widths of the light, `beta < r * fov_x / W`; "
        "`core px`) and elements whose volpath variance is exactly 0 (`zero-var`; a Z-test "
        "cannot judge them; `zero-var max` is the oracle's largest value there relative to the "
        "99th percentile of the reference). `block` is the same test on "
        f"{BLOCK}x{BLOCK}-pixel block means (variance = sum of the pixel variances / {BLOCK}^4; "
        "blocks touching the core left out, zero-variance pixels kept): it needs far fewer "
        "volpath events per element, so it stays valid where volpath's per-pixel estimate is "
        "too heavy-tailed for a Z-test, and it is more sensitive to a small bias. Bias: "
        "mean-luminance bias of the oracle against volpath in %, with volpath's 1-sigma noise "
        "(upper bound). "
        f"A scene passes when both variants reach a per-pixel pass rate >= {PASS_RATE_MIN}.",
        "",
        "| scene | variant | spp | median rel. s.e. | pass rate | tested | failed | core px "
        "| zero-var | zero-var max | mean z | std z | block pass | block mean z "
        "| bias % (all) | bias % (outside core) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for res in results:
        for v, r in res["variants"].items():
            lines.append(
                f"| {res['scene']} | {v} | {r['volpath_spp']} | "
                f"{r['volpath_median_rel_std_error']:.3f} | **{r['ztest_pass_rate']:.4f}** | "
                f"{r['elements_tested']} | {r['elements_failed']} | {r['core_pixels']} | "
                f"{r['zero_variance_elements']} | {r['zero_variance_max_test_over_scale']:.1e} | "
                f"{r['mean_z']:+.3f} | {r['std_z']:.3f} | {r['block_ztest_pass_rate']:.4f} | "
                f"{r['block_mean_z']:+.3f} | "
                f"{r['bias_percent']:+.2f} ± {r['bias_percent_sigma']:.2f} | "
                f"{r['bias_percent_outside_core']:+.2f} ± "
                f"{r['bias_percent_outside_core_sigma']:.2f} |")
    lines += ["", "Verdict per scene: " + ", ".join(
        f"{r['scene']}: **{r['verdict']}**" for r in results) + ".", ""]
    follow = [(res, name, v, r) for res in results
              for name, d in res.get("diagnostics", {}).items() for v, r in d.items()]
    if follow:
        lines += ["Follow-up renders (for the scenes whose per-pixel test above is not valid at "
                  "the reference spp; see the notes below): the same comparison against the same "
                  "oracle image, restricted to the window rendered.", "",
                  "| scene | follow-up | variant | integrator | spp | window | median rel. s.e. "
                  "| pass rate | tested | failed | core px | mean z | std z | block pass "
                  "| bias % (outside core) |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for res, name, v, r in follow:
            win = "full frame" if r["crop"] is None else (
                "x {0}..{3}, y {1}..{4}".format(*r["crop"], r["crop"][0] + r["crop"][2] - 1,
                                                r["crop"][1] + r["crop"][2] - 1))
            lines.append(
                f"| {res['scene']} | {name} | {v} | {r['integrator']} | {r['volpath_spp']} | "
                f"{win} | {r['volpath_median_rel_std_error']:.3f} | "
                f"**{r['ztest_pass_rate']:.4f}** | {r['elements_tested']} | "
                f"{r['elements_failed']} | {r['core_pixels']} | {r['mean_z']:+.3f} | "
                f"{r['std_z']:.3f} | {r['block_ztest_pass_rate']:.4f} | "
                f"{r['bias_percent_outside_core']:+.2f} ± "
                f"{r['bias_percent_outside_core_sigma']:.2f} |")
    rings = [k for k in results[0]["variants"]["full"].get("fail_rate_by_distance_px", {})]
    if rings:
        lines += ["", "Per-pixel failure rate by angular distance from the light (pixel widths; "
                  "elements tested in each ring in parentheses; `full` variant):", "",
                  "| scene | " + " | ".join(rings) + " |",
                  "|---|" + "---|" * len(rings)]
        for res in results:
            rr = res["variants"]["full"]["fail_rate_by_distance_px"]
            lines.append(f"| {res['scene']} | " + " | ".join(
                "-" if rr[k]["fail_rate"] is None else
                f"{rr[k]['fail_rate']:.4f} ({rr[k]['elements']})" for k in rings) + " |")
    o = results[0]["oracle"]
    lines += ["", "Oracle (`aa`) settings: " + ", ".join(
        f"{k} = {v}" for k, v in o.items() if k not in ("scene_sha256", "resolution"))
        + "; the same for every scene.", ""]
    n_pix = sum(r["passed_per_pixel"] for r in results)
    n_pass = sum(r["passed"] for r in results)
    lines.append(f"**{n_pix} of {len(results)} scenes pass the per-pixel test at the reference "
                 f"spp; {n_pass} of {len(results)} pass it or its follow-up.**" + (
                     "" if n_pass == len(results) else " Failing: " + ", ".join(
                         r["scene"] for r in results if not r["passed"]) + "."))
    lines += ["", *notes]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m validation.agreement",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", nargs="*", help="stems (default: every committed reference)")
    ap.add_argument("--references", default=REFERENCE_ROOT)
    ap.add_argument("--scene-dir", default=SCENE_DIR, help="folder of the scene XMLs")
    ap.add_argument("--out", default=REPORT_DIR, help="report folder (default reports/)")
    args = ap.parse_args(argv)
    if not os.path.isdir(args.references):
        print(f"error: no references folder {args.references}", file=sys.stderr)
        return 2
    have = sorted(d for d in os.listdir(args.references)
                  if os.path.isfile(os.path.join(args.references, d, d + ".json")))
    stems = args.scenes or have
    missing = sorted(set(stems) - set(have))
    if missing or not stems:
        print(f"error: no committed references for {', '.join(missing) or 'any scene'}; "
              "build them with python -m validation.ground_truth --all", file=sys.stderr)
        return 2
    results = [scene_agreement(s, args.references, args.scene_dir) for s in stems]
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "oracle_agreement.json"), "w") as f:
        json.dump({"z": Z, "core_radius_px": CORE_RADIUS_PX, "pass_rate_min": PASS_RATE_MIN,
                   "scenes": results}, f, indent=2)
        f.write("\n")
    md = _markdown(results, NOTES)
    with open(os.path.join(args.out, "oracle_agreement.md"), "w") as f:
        f.write(md)
    print(md)
    return 0 if all(r["passed"] for r in results) else 1


def simple_scene(res=24, light="spot", sigma_t=0.3, albedo=0.8, g=0.3, reflectance=0.5,
                 occluder=True, light_in_view=False, near_clip=0.01, far_clip=1e4) -> dict:
    """A small ``load_dict`` test scene: fog, floor, optional occluder cube, point/spot light.

    Camera at (0, 1, -6) looking at (0, 0.5, 0); the light is above the occluder, outside the
    view unless ``light_in_view``.
    """
    T = mi.ScalarTransform4f
    sig = np.broadcast_to(np.asarray(sigma_t, dtype=float), 3)
    scale = float(sig.max()) or 1.0
    s = {"type": "scene",
         "fog": {"type": "homogeneous", "id": "fog", "scale": scale,
                 "sigma_t": {"type": "rgb", "value": (sig / scale).tolist()},
                 "albedo": {"type": "rgb", "value": np.broadcast_to(albedo, 3).tolist()},
                 "phase": {"type": "hg", "g": g} if g else {"type": "isotropic"}},
         "sensor": {"type": "perspective", "fov": 50, "near_clip": near_clip,
                    "far_clip": far_clip,
                    "to_world": T().look_at(origin=[0, 1, -6], target=[0, 0.5, 0], up=[0, 1, 0]),
                    "medium": {"type": "ref", "id": "fog"},
                    "film": {"type": "hdrfilm", "width": res, "height": res,
                             "rfilter": {"type": "box"}},
                    "sampler": {"type": "independent"}}}
    if reflectance is not None:
        s["floor"] = {"type": "rectangle",
                      "to_world": T().translate([0, -1, 0]).rotate([1, 0, 0], -90).scale(6),
                      "bsdf": {"type": "diffuse",
                               "reflectance": {"type": "rgb", "value": [reflectance] * 3}}}
        if occluder:
            s["box"] = {"type": "cube",
                        "to_world": T().translate([0.3, 0.3, 0.5]).scale(0.4),
                        "bsdf": {"type": "diffuse",
                                 "reflectance": {"type": "rgb", "value": [0.7, 0.3, 0.2]}}}
    y = 2.6 if light_in_view else 6.0
    if light == "spot":
        s["light"] = {"type": "spot", "cutoff_angle": 35, "beam_width": 20,
                      "to_world": T().look_at(origin=[0.2, y, 1], target=[0.2, -1, 0.6],
                                              up=[0, 0, 1]),
                      "intensity": {"type": "rgb", "value": [30, 30, 30]}}
    else:
        s["light"] = {"type": "point", "position": [0.4, y, 1.0],
                      "intensity": {"type": "rgb", "value": [30, 30, 30]}}
    return s


if __name__ == "__main__":
    sys.exit(main())
