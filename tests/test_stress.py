"""Stress suite (issue 6): named degenerate cases, float32 geometry against float64, corrupt
stage inputs, and the property-based random cases of ``validation.stress``."""
import math
import os
from dataclasses import replace

import epi_scatter  # noqa: F401  (selects LLVM before drjit/mitsuba)
import numpy as np
import pytest

from conftest import (camera_dict, floor_dict, point_light, scene_dict, setup_of, sphere_dict, to_np,
                      to_vec3)
from epi_scatter import Settings, render
from epi_scatter.epipolar import BETA_GAP, make_frame, view_angles
from validation import metrics
from validation.oracle import inscatter_brute_force, render_oracle


def brute_force_image(setup, rays_dir, start, depth):
    """In-scatter per ray by the numpy t-quadrature (no occluders), from the ray origin."""
    med, light = setup.medium, setup.light
    C = setup.camera.origin
    return np.array([inscatter_brute_force(C + s * d, d, t - s, light.position, light.intensity,
                                           med.sigma_t, med.sigma_s, med.g, n=20_000)
                     for d, s, t in zip(rays_dir, start, depth)])


def rays_of(result):
    cam = result.parts["rays"]
    return to_np(cam.direction), to_np(cam.start), to_np(cam.depth)


# ------------------------------------------------------------------------------------------
# Named degenerate cases
# ------------------------------------------------------------------------------------------
def test_light_behind_camera_on_the_axis():
    """The 0/0 limit of docs/design.md §2: the light right behind the camera, the centre pixel of an
    odd image looks exactly away from it (beta = pi in float32). Expected: that pixel is the
    finite limit ``sigma_s I rho(pi) / D * Int_0^1 exp(-sigma_t D (1 + u) / (1 - u)) du``
    (the t-quadrature), not 0 (the value before view_angles/sin_beta: float32 pi - beta = 0)
    nor NaN. Measured relative error against the t-quadrature: 2.3e-6 (all pixels)."""
    cam = camera_dict((0.0, 0.0, 6.0), (0.0, 0.0, 0.0), fov=40, width=9, height=9,
                      sigma_t=0.1, albedo=0.8)
    setup = setup_of(scene_dict(cam, point_light((0.0, 0.0, 8.0), 10.0)))
    r = render(setup)
    assert r.stages["beta"][4, 4] == np.float32(math.pi - BETA_GAP)
    ref = brute_force_image(setup, *rays_of(r)).reshape(9, 9, 3)
    rel = np.abs(r.inscatter / ref - 1)
    assert rel.max() <= 1e-4, rel.max()


def _scene(sigma_t=0.1, albedo=0.8, g=None, light=(0.8, 1.2, 0.0), res=12, near_clip=None,
           far_clip=None, shapes=True, **cam):
    c = camera_dict(cam.pop("origin", (0.0, 0.0, 6.0)), cam.pop("target", (0.0, 0.0, 0.0)),
                    fov=50, width=res, height=res, sigma_t=sigma_t, albedo=albedo, g=g,
                    near_clip=near_clip, far_clip=far_clip)
    extra = dict(floor=floor_dict(5.0, -1.0), ball=sphere_dict((0.3, 0.2, 0.5), 0.4)) if shapes else {}
    extra.update(cam)
    extra = {k: v for k, v in extra.items() if v is not None}
    return setup_of(scene_dict(c, point_light(light, 10.0), **extra))


def _finite_non_negative(r):
    for img in (r.image, r.inscatter, r.surface):
        assert np.all(np.isfinite(img)) and np.all(img >= 0)


def test_kernel_underflow_in_float32():
    """sigma_t D = 80 x 6.2 = 500 and 160 optical depths in front of the near clip (2): the
    kernel exp(-sigma_t D ...) is below float32's range (the float64 tables round to 0) and
    exp(sigma_t near) overflows float32. Expected: finite, non-negative, and 0 within 1e-30 of
    the emitted intensity (measured: 0, as the oracle's float64 sums rounded to float32).
    Before the log-space near-clip factor the whole image was NaN (0 * inf)."""
    setup = _scene(sigma_t=80.0, near_clip=2.0)
    r = render(setup)
    _finite_non_negative(r)
    ref = render_oracle(setup, steps=256, shadow_epsilon=0.0)
    assert np.abs(r.image - ref.full).max() <= 1e-30 * setup.light.intensity[0]


def test_sigma_t_zero_and_its_limit():
    """sigma_t = 0: nothing scatters (sigma_s = albedo sigma_t = 0): the in-scatter is skipped
    and says so, the image is the unattenuated surface term. sigma_t = 1e-7 (albedo 1,
    sigma_t D = 6e-7, far clip 1e30): the closed form ``sigma_s I (pi - beta) / (4 pi D sin beta)``
    on every (sky) pixel. Measured ratio to it 1 - 5.7e-4 .. 1 - 1.2e-5; 1 - 1.06e-3 .. 1 - 4e-4
    when the cumulative table G(u) lost half of its last cell (1/1023), the kernel taken as
    linear down to its limit 0 at u = 1 although it stays ~1/(4 pi) up to 1 - u ~ sigma_t D
    (now ``lowrank.last_cell``)."""
    r0 = render(_scene(sigma_t=0.0))
    assert "inscatter" in r0.skipped and np.all(r0.inscatter == 0)
    assert np.array_equal(r0.image, r0.surface) and r0.surface.max() > 0
    setup = _scene(sigma_t=1e-7, albedo=1.0, shapes=False, far_clip=1e30)
    r = render(setup)
    beta = r.stages["beta"].astype(np.float64)
    D = setup.camera_light_distance
    want = 1e-7 * 10.0 * (math.pi - beta) / (4 * math.pi * D * np.sin(beta))
    rel = np.abs(r.inscatter[..., 0] / want - 1)
    assert rel.max() <= 1e-3, rel.max()


@pytest.mark.parametrize("g, settings, bound", [
    (0.99, Settings(), 0.05),
    (0.99, Settings(rank=16, kernel_grid=(256, 256)), 1e-4),
    (-0.99, Settings(rank=16, kernel_grid=(256, 256)), 0.03),
])
def test_peaked_phase_functions(g, settings, bound):
    """g = +-0.99, the light in view, an occluder: finite and non-negative; in-scatter relMSE
    against the oracle within ``bound``. The peak of rho (width ~1 - |g| = 0.01 rad in theta)
    is narrower than the kernel grid's cells (64 in u), so the SVD tables need a finer grid
    and a higher rank. Measured: g = 0.99 default 0.031, rank 16 / 256^2 4.8e-5; g = -0.99
    rank 16 / 256^2 0.019. g = -0.99 with the default settings misses by far (relMSE 2.1: the
    back-scatter peak at u -> 1, theta -> pi falls between the grid's last samples), reported
    in reports/stress_summary.md, not asserted."""
    setup = _scene(g=g)
    r = render(setup, settings)
    _finite_non_negative(r)
    ref = render_oracle(setup, steps=4096, shadow_epsilon=0.0)
    err = metrics.compute("relmse", ref.inscatter, r.inscatter)
    assert err <= bound, err


@pytest.mark.parametrize("light", [(0.8, 1.2, 0.0), (0.3, -0.2, 9.0), (40.0, 0.0, 6.0)])
def test_every_pixel_sky(light):
    """No shape at all (every camera ray leaves to the far clip): the surface term is exactly 0
    and the in-scatter matches the t-quadrature; light in view, behind the camera, beside it.
    Measured max relative error 1.8e-4 (the pixel nearest the light), 1.4e-5, 9.7e-5."""
    setup = _scene(light=light, shapes=False, res=8)
    r = render(setup)
    _finite_non_negative(r)
    assert np.all(r.surface == 0)
    ref = brute_force_image(setup, *rays_of(r)).reshape(8, 8, 3)
    rel = np.abs(r.inscatter / ref - 1)
    assert rel.max() <= 5e-4, rel.max()


def test_occluder_touching_the_camera():
    """A sphere whose surface passes through the camera, beside the view axis: the rays on one
    side start inside it (at the near clip) and see its unlit inside 0.06 .. 0.8 away, the
    others the open fog. Expected: finite, non-negative, full-image relMSE against the oracle
    <= 1e-4 (measured 4.8e-6; inside the sphere the in-scatter leaks at most 2.5e-4 of the
    outside neighbour's value, through the gamma discretisation next to the camera)."""
    setup = _scene(res=16, ball=None, touching=sphere_dict((1.0, 0.0, 6.0), 1.0))
    r = render(setup)
    _finite_non_negative(r)
    assert r.stages["depth"].min() < 0.1
    ref = render_oracle(setup, steps=1024, shadow_epsilon=0.0)
    err = metrics.compute("relmse", ref.full, r.image)
    assert err <= 1e-4, err


def test_light_inside_an_occluder_resampled_shadow_map():
    """The light inside a closed sphere, resample mode: every shadow-map texel is at the
    sphere (r = 0.5), so every rectified light ray is blocked. Expected (as in trace mode,
    tests/test_pipeline.py): the surface exactly 0, the in-scatter leak through the
    discretisation bounded, <= 1e-3 of the unshadowed in-scatter's maximum (measured 1.6e-4)."""
    light = (0.0, 0.0, 2.0)
    r = render(_scene(light=light, shapes=False, shell=sphere_dict(light, 0.5), res=16),
               Settings(rectification="resample", shadow_map_size=64))
    free = render(_scene(light=light, shapes=False, res=16))
    _finite_non_negative(r)
    assert r.surface.max() == 0.0
    leak = r.inscatter.max() / free.inscatter.max()
    assert leak <= 1e-3, leak


# ------------------------------------------------------------------------------------------
# float32 geometry against float64 on the same float32 inputs
# ------------------------------------------------------------------------------------------
def _directions(frame, beta, alpha):
    e = np.cos(alpha)[:, None] * frame.e1 + np.sin(alpha)[:, None] * frame.e2
    w = np.cos(beta)[:, None] * frame.a + np.sin(beta)[:, None] * e
    return w.astype(np.float32).astype(np.float64)


def test_view_angles_float32_near_the_axis(rng):
    """beta within 1e-7 .. 0.3 rad of the axis (0) and of the anti-axis (pi): float32
    view_angles against float64 on the same float32 directions. Near 0 the halo 1/sin(beta)
    needs beta to a relative accuracy: measured 8.6e-7 (acos(w.a) had 2.9e3, i.e. 3e-4 rad
    absolute). Near pi the radiance is smooth (the finite limit), so the absolute error
    counts: measured 2.7e-7 rad (about one float32 ulp of pi) where beta < pi - BETA_GAP. alpha:
    measured |d alpha| sin(beta) <= 1.9e-7 (the across-axis offset is exact to float32)."""
    frame = make_frame([0.1, 0.2, 0.3], [1.3, -0.4, 2.0])
    a, e1, e2 = (v.astype(np.float32).astype(np.float64) for v in (frame.a, frame.e1, frame.e2))
    gap = 10 ** rng.uniform(-7, -0.5, 20000)
    alpha = rng.uniform(-math.pi, math.pi, gap.size)
    for anti in (False, True):
        w = _directions(frame, math.pi - gap if anti else gap, alpha)
        beta, alf = (to_np(x) for x in view_angles(frame, to_vec3(w)))
        ref = 2 * np.arctan2(np.linalg.norm(w - a, axis=1), np.linalg.norm(w + a, axis=1))
        across = w - (w @ a)[:, None] * a
        ref_alpha = np.arctan2(across @ e2, across @ e1)
        if anti:
            keep = ref < math.pi - BETA_GAP
            assert np.abs(beta - ref)[keep].max() <= 3e-7
            assert np.all(beta[~keep] == np.float32(math.pi - BETA_GAP))
        else:
            assert np.max(np.abs(beta / ref - 1)) <= 2e-6
        d_alpha = np.abs((alf - ref_alpha + math.pi) % (2 * math.pi) - math.pi)
        assert np.max(d_alpha * np.sin(ref)) <= 5e-7


# ------------------------------------------------------------------------------------------
# Property-based: random cases of validation.stress (fast slice; the long mode runs 1000)
# ------------------------------------------------------------------------------------------
from hypothesis import HealthCheck, Phase, assume, given, settings as hsettings, strategies as st  # noqa: E402

from validation import stress  # noqa: E402

FAST_SAMPLES = 1 << 12        # slices x gamma samples (cost of the fast slice)
FAST_CASES = 36               # fixed cases of the default run (deterministic: seed FAST_SEED)
FAST_SEED = 6
# No shrinking: each example renders and runs the oracle (seconds); hypothesis spent > 5 min
# shrinking one failure. The failing case is printed whole instead.
NO_SHRINK = (Phase.explicit, Phase.reuse, Phase.generate)


def _unit(size_limit):
    """Unit-cube coordinates; the image coordinates (9, 10) up to ``size_limit``."""
    u = st.floats(0.0, 1.0)
    small = st.floats(0.0, size_limit)
    return st.tuples(*([u] * 9 + [small, small] + [u] * (stress.N_UNIT - 11)))


def _check_case(case, steps):
    rec = stress.check_case(case, steps=steps)
    rerun = f"rerun: stress.check_case(stress.{case!r}, steps={steps}) -> {rec}"
    assert rec["finite"] and rec["non_negative"], rerun
    assert rec["max_iterations"] <= rec["iteration_bound"] and rec["unfinished"] == 0, rerun
    assert not stress.over_bound(rec) or rec["warnings"], rerun    # within, or it says so


def _check(placement, u, steps=128, max_samples=FAST_SAMPLES):
    case = stress.case_from_unit(placement, u, max_samples)
    # Labelled outside the method (reported by the long mode, not asserted): stress.known_failure.
    assume(stress.known_failure(case) is None)
    _check_case(case, steps)


def _fast_cases():
    """FAST_CASES cases of a fixed seed, every placement in turn, images 1x1 .. 4x4,
    slices x gamma samples <= FAST_SAMPLES, none labelled by stress.known_failure."""
    rng, cases = np.random.default_rng(FAST_SEED), []
    while len(cases) < FAST_CASES:
        u = rng.random(stress.N_UNIT)
        u[9:11] *= 4 / 16
        c = stress.case_from_unit(stress.PLACEMENTS[len(cases) % len(stress.PLACEMENTS)], u,
                                  FAST_SAMPLES)
        if stress.known_failure(c) is None:
            cases.append(c)
    return cases


@pytest.mark.parametrize("case", _fast_cases(), ids=lambda c: c.placement)
def test_random_cases_fast(case):
    """Default run: fixed random cases (``_fast_cases``), oracle with 128 steps: finite,
    >= 0, walks within 2n, in-scatter floored relMSE within stress.error_bound. A failure
    prints the whole case and the line that reruns it."""
    _check_case(case, steps=128)


DEFAULT_FAST = 3               # defaults-family cases of the default run (seed FAST_SEED)


def _default_cases():
    """DEFAULT_FAST defaults-family cases (``Settings()``), placements in turn, images 8 .. 14
    pixels a side, none labelled by known_failure."""
    rng, cases = np.random.default_rng(FAST_SEED), []
    while len(cases) < DEFAULT_FAST:
        u = rng.random(stress.N_UNIT)
        u[9:11] *= 0.25
        c = stress.default_case_from_unit(stress.PLACEMENTS[len(cases)], u)
        if stress.known_failure(c) is None:
            cases.append(c)
    return cases


@pytest.mark.parametrize("case", _default_cases(), ids=lambda c: c.placement)
def test_default_settings_cases_fast(case):
    """Random scenes at ``Settings()`` (the defaults family): within the README's promise,
    in-scatter floored relMSE <= 2e-4, or warned (the committed run of 100:
    reports/stress_defaults)."""
    assert stress.settings_of(case) == Settings()
    rec = stress.check_case(case, steps=256)
    assert rec["bound"] == stress.DEFAULTS_BOUND and rec["reason"] == stress.DEFAULTS, rec
    assert rec["ok"], f"rerun: stress.check_case(stress.{case!r}, steps=256) -> {rec}"


def test_far_light_with_sky_rays():
    """A light 8800 away (sigma_t D = 45), rays to the far clip 1e4 (the committed defaults
    run's silent failure before the fix): the shapes lie within 3e-3 rad of the light, which
    the default spacing (3e-3) gave one cell; now half the samples cover them and the rays
    beyond take the last sample's light (``light_pass._gamma_samples``). The oracle needs
    more than 256 steps here (``converged_reference``: at 256 it is 4e-3 off); against the
    converged one the render is within the README's 2e-4."""
    case = stress.Case("far", (496.36073494265895, -4946.543008108038, 7270.1194844260635),
                       0.005173976533963417, 0.12740300904890633, -0.8443454474453486, None,
                       1024, 4, 20, 12, True, "trace", True)
    rec = stress.check_case(case, steps=256)
    assert rec["ok"] and rec["relmse"] <= stress.DEFAULTS_BOUND / 10, rec
    assert rec["oracle_steps"] >= 2048 and rec["oracle_change"] <= stress.REF_CHANGE


def test_verdicts_are_counted():
    """``summarise`` counts each checked case: within its bound, over and warned, over and
    silent (a failure), warned within a looser class bound but over the promise (2e-4),
    warned but within both (a false alarm); refusals and exceptions apart."""
    def rec(relmse, warnings, reason="resolved settings"):
        r = {"case": {}, "reason": reason, "bound": 0.01, "relmse": relmse,
             "warnings": warnings}
        r["failures"] = ["error"] if stress.over_bound(r) and not warnings else []
        r["ok"] = not r["failures"]
        return r
    records = [rec(0.001, []), rec(0.001, []), rec(0.5, ["table error"]), rec(math.nan, []),
               rec(0.002, ["lamp/table error", "spot/table error", "phase peak"]),
               rec(1e-4, ["table error"]),
               {"case": {}, "ok": True, "failures": [], "refused": "move it closer",
                "warnings": [], "relmse": 0.0}]
    s = stress.summarise(records, 0)
    assert s["verdicts"] == {"within": 2, "warned": 1, "silent": 1, "warned, looser bound": 1,
                             "false alarm": 1}
    assert s["warning_keys"] == {"table error": 3, "phase peak": 1}
    assert s["failed"] == 1
    assert [c["verdict"] for c in s["warned_cases"]] == ["warned", "warned, looser bound",
                                                         "false alarm"]


def test_floored_relmse():
    """Where the reference is bright the floored relMSE is metrics.relmse; over a nearly black
    reference (1e-36, unshadowed scale 1e-15) a 1e-18 leak counts as 1e-3 of the unshadowed
    level (per pixel (1e-3)^2 / eps = 1e-4), a 10 % error of that level on every pixel as 1."""
    rng = np.random.default_rng(0)
    ref = rng.uniform(0.5, 1.5, (4, 4, 3))
    test = ref * rng.uniform(0.9, 1.1, ref.shape)
    assert stress.floored_relmse(ref, test, 0.1) == pytest.approx(metrics.relmse(ref, test), 1e-12)
    dark = np.full((4, 4, 3), 1e-36)
    assert metrics.relmse(dark, dark + 1e-18) > 1e30
    assert stress.floored_relmse(dark, dark + 1e-18, 1e-15) == pytest.approx(1e-4, 1e-6)
    assert stress.floored_relmse(dark, dark + 1e-16, 1e-15) == pytest.approx(1.0, 1e-6)


def test_range_bound():
    """Coarse visibility guarantees 0 <= ours <= 1.1 U only: every image in that range is
    within range_bound, 1.2 U on the pixels the reference has in shadow is not."""
    U = np.full((3, 3, 3), 2.0)
    ref = U.copy()
    ref[0] = 0.0                                 # one row in shadow
    bound = stress.range_bound(ref, U, stress._scale(U))
    for test in (np.zeros_like(U), 1.1 * U, ref):
        assert stress.floored_relmse(ref, test, stress._scale(U)) <= bound
    assert stress.floored_relmse(ref, np.where(ref == 0, 1.2 * U, ref), stress._scale(U)) > bound


def test_nearly_black_reference_case():
    """The case of reports/stress_summary (seed 0) whose raw relMSE was 1.1e37: the sphere
    shadows nearly all in-scatter (oracle ~1e-36), ours leaks ~1e-18 at its silhouette with
    52 slices, ~1e-3 of the unshadowed level. The checker calls it coarse (a visible segment
    spans 2.5 gamma cells); the floored relMSE is within even the resolved bound 0.01
    (measured 4.8e-4)."""
    case = stress.Case("frustum", (0.5076, -1.523, -1.161), 4.634, 0.1592, 0.05433, 52, 256, 4,
                       6, 6, True, "trace")
    rec = stress.check_case(case, steps=256)
    assert rec["relmse_raw"] > 1e20, rec
    assert rec["ok"] and rec["relmse"] <= 0.01, rec


@pytest.mark.slow
@hsettings(max_examples=1000, deadline=None, derandomize=True, database=None,
           phases=NO_SHRINK,
           suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(st.sampled_from(stress.PLACEMENTS), _unit(1.0))
def test_random_cases_slow(placement, u):
    """Images up to 16x16, slices x gamma samples up to stress.MAX_SAMPLES, oracle 512 steps."""
    _check(placement, u, steps=512, max_samples=stress.MAX_SAMPLES)


@pytest.mark.parametrize("corner", [0.0, 1.0])
def test_unit_cube_corners(corner):
    """The cube's corners are the extremes of the issue: sigma_t = 0 or sigma_t D = 50,
    albedo 0 or 1, g = -+0.99, 1 or 4096 slices (reduced by the cost cap), 2 or 8192 gamma
    samples, rank 1 or 16, 1x1 or 16x16 images."""
    c = stress.case_from_unit("frustum", [corner] * stress.N_UNIT, max_samples=1 << 30)
    if corner == 0.0:
        assert (c.sigma_t, c.albedo, c.g, c.slices, c.gamma_samples, c.rank, c.width, c.height) \
            == (0.0, 0.0, -0.99, 1, 2, 1, 1, 1)
    else:
        assert c.sigma_t * c.distance == pytest.approx(50.0) and c.albedo == 1.0
        assert (c.g, c.slices, c.gamma_samples, c.rank, c.width, c.height) == \
            (0.99, 4096, 8192, 16, 16, 16)


# ------------------------------------------------------------------------------------------
# Corrupt stage inputs: NaN, +-inf, negative and unsorted values in one stage's output inside
# render(), in a subprocess under a timeout (a hang fails the test instead of freezing it).
# ------------------------------------------------------------------------------------------
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402

CORRUPT = """
import json, sys
import epi_scatter
import drjit as dr, mitsuba as mi, numpy as np
import epi_scatter.light_pass as P
from epi_scatter import Settings, render
from validation.stress import Case, scene_of
stage = sys.argv[1]
kind = None
VALUES = {"nan": np.nan, "+inf": np.inf, "-inf": -np.inf, "negative": -1.0}
rng = np.random.default_rng(5)

def spoil(a):
    a = np.array(a, np.float32)
    pick = rng.random(a.size) < 0.2
    if kind == "unsorted":
        a[pick] = rng.permutation(a[pick]) if stage != "tree" else rng.uniform(-2, 2, pick.sum())
    else:
        a[pick] = VALUES[kind]
    return mi.Float(a)

if stage == "shadow_map":
    orig = P.render_shadow_map
    def patched(*a, **k):
        sm = orig(*a, **k); sm.distance = spoil(sm.distance); return sm
    P.render_shadow_map = patched
elif stage == "rectified":
    orig = P.rectify
    def patched(*a, **k):
        r = orig(*a, **k); r.B = spoil(r.B); return r
    P.rectify = patched
else:
    orig = P.build_tree
    def patched(*a, **k):
        t = orig(*a, **k); t.nodes = spoil(t.nodes); return t
    P.build_tree = patched
case = Case("frustum", (0.8, 1.2, 0.0), 0.15, 0.8, 0.2, 64, 256, 4, 12, 12, True,
            "resample" if stage == "shadow_map" else "trace")
for kind in ("nan", "+inf", "-inf", "negative", "unsorted"):
    r = render(scene_of(case), Settings(slices=64, gamma_samples=256, shadow_map_size=64,
                                        rectification=case.rectification, skips=False,
                                        validate="trees"))
    it = r.stages.get("iterations")
    print(json.dumps({"kind": kind, "finite": bool(np.isfinite(r.image).all()),
                      "corrupt": int(r.stages["corrupt"].sum()),
                      "non_negative": bool((r.image >= 0).all()), "max_iterations": int(it.max()),
                      "bound": 2 * 256, "unfinished": int(r.stages["unfinished"].sum())}))
"""


@pytest.mark.parametrize("stage", ["shadow_map", "rectified", "tree"])
def test_corrupt_stage_data_terminates_finite(stage):
    """20 % of the shadow map (resample mode), rectified map or tree set to NaN, +inf, -inf,
    -1 or shuffled (the tree: random values, min > max): every render ends, the
    image is finite and >= 0, every walk within its 2n bound, none unfinished (measured: at
    most 401 of 512 iterations), all five renders of a stage within 120 s. The rays that read
    spoilt slices are reported (stages['corrupt'], Settings.validate="trees") wherever the
    values are invalid: NaN and negatives everywhere, -inf in the map of a point light, any
    change of a tree. +inf distances or angles mean "no occluder" and -inf distances "no hit",
    and shuffled map values are valid values: those cannot be told from real data."""
    out = subprocess.run([sys.executable, "-c", CORRUPT, stage], capture_output=True, text=True,
                         timeout=120, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert out.returncode == 0, out.stderr[-2000:]
    recs = [json.loads(line) for line in out.stdout.strip().splitlines()[-5:]]
    assert [r["kind"] for r in recs] == ["nan", "+inf", "-inf", "negative", "unsorted"]
    detectable = {"shadow_map": {"nan", "negative"}, "rectified": {"nan", "negative", "-inf"},
                  "tree": {"nan", "+inf", "-inf", "negative", "unsorted"}}[stage]
    for rec in recs:
        assert rec["finite"] and rec["non_negative"], rec
        assert rec["max_iterations"] <= rec["bound"] and rec["unfinished"] == 0, rec
        assert (rec["corrupt"] > 0) == (rec["kind"] in detectable), rec


# ------------------------------------------------------------------------------------------
# The lamps family (validation.stress.LampCase): several lights, textures, fog volumes
# ------------------------------------------------------------------------------------------
def _on_volume(case, local, off):
    """World point ``off`` outside (< 0: inside) the face or surface point ``local`` of the
    case's unit cube or sphere, along its normal (``local`` on the +x face / unit sphere)."""
    m = case.to_world()
    n = m[:3, :3] @ np.array([1.0, 0.0, 0.0] if case.fog == "cube" else local)
    p = m[:3, :3] @ np.asarray(local, float) + m[:3, 3] + off * n / np.linalg.norm(n)
    return tuple(float(x) for x in p)


def _lamp_cases():
    """Named LampCases: every lamp kind and texture, the fog filling the scene or inside a
    cube (camera outside and inside) or a sphere, a lamp within 1e-3 of the boundary on
    either side, a spot facing away and a zero-intensity lamp (skipped), and a refusal."""
    L, C = stress.Lamp, stress.LampCase
    grey = (0.3,) * 3
    cube = C((), "cube", (0.6, 1.6, 4.0), (0.0, 1.2, 0.0), (0.0, 1.2, 0.0), 1.2, 30.0, grey,
             0.8, 0.3, 10, 9, True)
    sphere = C((), "sphere", (-0.3, 1.4, 3.5), (0.0, 1.3, 0.0), (0.0, 1.3, 0.0), 1.1, 0.0,
               grey, 0.7, -0.2, 9, 10, True)
    inside = replace(cube, camera=(0.3, 1.0, 0.6), target=(0.0, 0.8, -1.0),
                     sigma_t=(0.5, 0.3, 0.2))
    return {
        "spots in scene fog": C(
            (L("spot", (1.0, 2.5, 1.0), (0.0, 0.0, 0.0), 20.0, 30.0),
             L("spot", (-1.2, 2.0, 0.5), (0.0, 0.3, 0.0), 25.0, 35.0, "checker", 3),
             L("spot", (0.3, 2.8, -0.8), (0.2, 0.0, 0.3), 30.0, 25.0, "colour", 4)),
            "scene", (0.0, 0.75, 6.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0, 0.0,
            (0.15, 0.1, 0.05), 0.8, 0.2, 10, 8, True),
        "cube, camera outside": replace(cube, lamps=(
            L("point", _on_volume(cube, (1.0, 0.3, -0.2), -4e-4), (0, 0, 0), 15.0, 0.0),
            L("projector", (0.2, 1.5, 0.1), (-0.5, 0.8, -0.6), 2.0, 45.0, "grey", 7))),
        "cube, camera inside, chromatic": replace(inside, lamps=(
            L("projector", (0.5, 1.8, 0.3), (0.0, 0.5, -0.8), 4.0, 40.0),
            L("point", (-0.4, 0.9, -0.5), (0, 0, 0), 10.0, 0.0))),
        "sphere, lamps outside and on the boundary": replace(sphere, lamps=(
            L("projector", (1.5, 2.6, 1.0), (0.0, 1.2, 0.0), 3.0, 35.0, "colour", 6),
            L("point", _on_volume(sphere, (0.0, 0.6, 0.8), 5e-4), (0, 0, 0), 8.0, 0.0),
            L("spot", _on_volume(sphere, (0.6, 0.8, 0.0), -7e-4), (0.0, 0.8, 0.0), 25.0,
              40.0, "grey", 5))),
        "skipped lamps": C(
            (L("point", (0.8, 1.2, 0.0), (0, 0, 0), 10.0, 0.0),
             L("spot", (0.0, 0.9, 7.2), (0.1, 1.0, 9.0), 30.0, 40.0, away=True),
             L("projector", (-0.5, 2.0, 0.0), (0.0, 0.0, 0.0), 0.0, 30.0)),
            "scene", (0.0, 0.75, 6.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0, 0.0,
            (0.2,) * 3, 0.8, 0.0, 8, 8, False),
        "refused: chromatic volume, a lamp outside": replace(cube, sigma_t=(0.5, 0.3, 0.2), lamps=(
            L("point", (0.0, 3.0, 0.0), (0, 0, 0), 10.0, 0.0),)),
    }


LAMP_CASES = _lamp_cases()


@pytest.mark.parametrize("name", list(LAMP_CASES))
def test_lamp_cases_fast(name):
    """Fixed lamps-family cases (``_lamp_cases``), oracle with 256 steps: finite, >= 0, walks
    within 2n, floored relMSE within stress.error_bound, the lights' parts summing to the
    in-scatter, the skipped lamps' parts 0 and their reasons given; the refusal is the
    renderer's SceneError."""
    case = LAMP_CASES[name]
    rec = stress.check_case(case, steps=256)
    assert rec["ok"], f"rerun: stress.check_case(stress.{case!r}) -> {rec}"
    if name.startswith("refused"):
        assert rec["refused"] == "is chromatic" and "chromatic" in rec["error"], rec
        return
    assert stress.known_failure(case) is None and rec["bound"] < math.inf and rec["relmse"] > 0, rec
    if name == "skipped lamps":
        assert rec["skipped"].keys() == {"lamp1", "lamp2"}, rec


def test_lamp_cases_cover_the_family():
    """The fixed cases hold every lamp kind and texture, both volume shapes, the camera on
    both sides of a volume and lamps within stress.BOUNDARY of it on both sides."""
    cases = list(LAMP_CASES.values())
    kinds = {(lp.kind, lp.texture) for c in cases for lp in c.lamps}
    assert kinds >= set(stress.LAMP_KINDS), set(stress.LAMP_KINDS) - kinds
    vol = [c for c in cases if c.fog != "scene"]
    assert {c.fog for c in vol} == {"cube", "sphere"}
    assert {c.margin(c.camera) < 0 for c in vol} == {True, False}
    near = [c.margin(lp.position) for c in vol for lp in c.lamps
            if abs(c.margin(lp.position)) < stress.BOUNDARY]
    assert min(near) < 0 < max(near)


@pytest.mark.slow
@hsettings(max_examples=200, deadline=None, derandomize=True, database=None,
           phases=NO_SHRINK, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.floats(0.0, 1.0), min_size=stress.N_LAMP_UNIT, max_size=stress.N_LAMP_UNIT))
def test_lamp_cases_slow(u):
    """Lamps-family cases (stress.lamp_case_from_unit), oracle 512 steps; refusals must be
    the renderer's SceneError; cases labelled by stress.known_failure are left out."""
    case = stress.lamp_case_from_unit(u)
    assume(stress.known_failure(case) is None)
    rec = stress.check_case(case, steps=512)
    assert rec["ok"], f"rerun: stress.check_case(stress.{case!r}, steps=512) -> {rec}"


def test_spots_lighting_a_dim_part_of_dense_fog_warn():
    """A seed-0 lamps case (``epi-scatter stress --family lamps --cases 100 --seed 0``) that
    was over its bound without a warning: two grey-textured spots in fog of sigma_t 4.8, the
    camera 4.8 away, whose cones light only a dim part of the tables' rows (relMSE 0.011,
    bound 0.01); the tables' check under the lights' weights (``envelope.weighted_values``)
    names it (the visibility check also warns, with 3.6e-3: its two sides read the same
    tables, which are off where the cones light the rows)."""
    L = stress.Lamp
    case = stress.LampCase(
        (L("spot", (-1.7078053669787252, 0.8924095577423832, -2.570345396703808),
           (0.9428452264690033, 2.406476314672351, 1.2501850677835544), 21.66362239146552,
           42.88267354849738, "grey", 1137816137),
         L("spot", (0.6272549020435658, 0.7844201055027407, 3.564204214622115),
           (1.1156329192343915, 1.6761316314767862, 0.5592261476958258), 13.519343708729053,
           31.538755179658153, "grey", 2124727929)),
        "scene", (1.3945435270403088, 1.1189288703356604, 4.76482454542862), (0.0, 0.0, 0.0),
        (0.02967965545893997, 2.1541535683181534, -0.006108647067384065), 1.474529760176752,
        0.0, (4.765245837617255,) * 3, 0.4078574541594441, 0.01257218854916213, 9, 22, True)
    rec = stress.check_case(case, steps=256)
    assert stress.over_bound(rec) and "table error" in rec["warnings"], rec
    assert stress.verdict(rec) == "warned" and rec["ok"], rec


def test_coloured_spot_facing_away_says_why_under_light():
    """A spot with a coloured bitmap facing away from the view: skipped, part 0, and the
    reason under ``skipped["light"]`` as for a grey texture (found by the lamps family: it was
    under each channel pass's "r/light", "g/light", "b/light" only)."""
    case = replace(LAMP_CASES["skipped lamps"], lamps=(
        stress.Lamp("point", (0.8, 1.2, 0.0), (0, 0, 0), 10.0, 0.0),
        stress.Lamp("spot", (0.0, 0.9, 7.2), (0.1, 1.0, 9.0), 30.0, 40.0, "colour", 11, True)))
    rec = stress.check_case(case, steps=128)
    assert rec["ok"], rec


# ------------------------------------------------------------------------------------------
# The sun family (validation.stress.sun_case_from_unit): a directional light in a fog volume
# ------------------------------------------------------------------------------------------
def _sun_case(aim: str, seed: int = 3, camera_on_boundary: bool = False):
    """A sun-family case of ``aim`` (stress.SUN_AIMS); one lamp besides the sun at most."""
    u = np.random.default_rng(seed).random(stress.N_SUN_UNIT)
    u[0] = 0.5                                         # the sun and one lamp
    u[1] = 0.2                                         # a cube (the grazing aim needs one)
    u[2] = 0.97 if camera_on_boundary else 0.1         # camera on the boundary / inside
    u[17] = 0.9                                        # default settings
    u[stress.N_LAMP_UNIT] = (stress.SUN_AIMS.index(aim) + 0.5) / len(stress.SUN_AIMS)
    return stress.sun_case_from_unit(u)


@pytest.mark.parametrize("aim", [a if a in ("view axis", "behind", "grazing")
                                 else pytest.param(a, marks=pytest.mark.slow)   # 5 minutes
                                 for a in stress.SUN_AIMS])
def test_sun_cases_fast(aim):
    """One sun-family case per aim (the sun on the view axis, behind the camera, grazing a
    face of the cube, parallel to the screen, ...), oracle 256 steps: every check of
    ``check_case`` holds."""
    case = _sun_case(aim)
    assert case.lamps[0].kind == "sun" and case.lamps[0].aim == aim and case.fog == "cube"
    rec = stress.check_case(case, steps=256)
    assert rec["ok"], f"rerun: stress.check_case(stress.{case!r}) -> {rec}"
    assert rec["bound"] < math.inf and rec["relmse"] > 0, rec


def test_sun_case_camera_on_the_boundary_is_refused():
    rec = stress.check_case(_sun_case("sky", camera_on_boundary=True), steps=64)
    assert rec["ok"] and rec["refused"] == "lies on the boundary", rec
