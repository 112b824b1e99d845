"""epi_scatter.epipolar_sampling: the sample grid, the samples the rays need, the blend
against a numpy re-derivation from samples integrated one by one, and the fall-back to
per-ray integration (tolerance 0, depth edges, the light)."""
import dataclasses
import math

import epi_scatter  # noqa: F401  (selects LLVM before drjit/mitsuba)
import mitsuba as mi
import numpy as np
import pytest

from epi_scatter import Settings, load_scene, render
from epi_scatter.epipolar_sampling import (HALO_GUARD, needed_samples, ray_corners,
                                           sample_grid, trace_samples)
from epi_scatter.radiance import combine, integrate
from validation import stress
from validation.accuracy import scene_path

RES = 160


@pytest.fixture(scope="module")
def shafts():
    setup = load_scene(scene_path("shafts_point"), res=RES)
    return setup, render(setup, Settings())


def _grid(setup, r, settings=Settings()):
    return sample_grid(r.parts["slices"], setup.camera, settings.sample_spacing)


def test_grid_rows_cover_the_range_and_invert(shafts):
    setup, r = shafts
    sl = r.parts["slices"]
    grid = _grid(setup, r)
    b = grid.betas
    assert b[0] == sl.beta_range[0] and b[-1] <= sl.beta_range[1] and np.all(np.diff(b) > 0)
    np.testing.assert_allclose(grid.row(b), np.arange(grid.rows), atol=1e-9)
    step = Settings().sample_spacing * math.radians(setup.camera.fov_x) / RES
    gaps = np.diff(b)
    assert np.all(gaps <= step * 1.001)
    far = gaps[(b[:-1] > 8 * step) & (b[1:] < math.pi - 8 * step)]
    assert far.size and np.all(far >= 0.6 * step)      # h / f' = h / (1 + b / (8.25 step))
    near = gaps[b[:-1] < step]                         # the light is on screen: beta from 0
    assert near.size and np.all(near < 0.25 * step)


def test_needed_samples_hold_every_corner(shafts):
    """Every ray's 4 samples (numpy: the slice pair and row pair around it) are needed, and
    the corners point at them."""
    setup, r = shafts
    sl, grid = r.parts["slices"], _grid(setup, r)
    beta, alpha = (r.stages[k].ravel() for k in ("beta", "alpha"))
    corners = ray_corners(grid, sl, mi.Float(beta), mi.Float(alpha))
    index = np.asarray(needed_samples(grid, sl, corners))
    assert np.all(np.diff(index) > 0)
    have = set(index.tolist())
    for idx, _ in corners[0]:
        assert set(np.asarray(idx).tolist()) <= have
    for (i0, i1), (j0, j1), _ in _numpy_corners(grid, sl, beta, alpha):
        for i in (i0, i1):
            assert {int(i) * grid.rows + int(j0), int(i) * grid.rows + int(j1)} <= have


def _numpy_corners(grid, slices, beta, alpha):
    """Per ray: ((slice, second slice), (row, row + 1), (weights of the 4 samples))."""
    s = np.asarray(slices.coordinate(mi.Float(alpha)), np.float64)
    x = np.clip(grid.row(beta.astype(np.float64)), 0, grid.rows - 1)
    out = []
    for sk, xk in zip(s, x):
        j0 = min(int(np.floor(xk)), grid.rows - 2)
        i0 = math.floor(sk)
        i1, fs = i0 + 1, sk - i0
        fb = xk - j0
        wrap = (lambda i: i % slices.count) if slices.full_circle else (
            lambda i: min(max(i, 0), slices.count - 1))
        out.append(((wrap(i0), wrap(i1)), (j0, j0 + 1),
                    ((1 - fs) * (1 - fb), (1 - fs) * fb, fs * (1 - fb), fs * fb)))
    return out


def test_blend_matches_samples_integrated_one_by_one(shafts):
    """The in-scatter of interpolated rays is ``combine`` of the bilinear blend (numpy) of its
    4 samples' sums, each sample traced and integrated alone (on its slice): float32
    agreement."""
    setup, r = shafts
    p = r.parts
    sl, grid, ins = p["slices"], _grid(setup, r), p["inscatter"]
    sampled = np.asarray(ins.sampled)
    assert 0.3 < sampled.mean() < 1.0
    pick = np.flatnonzero(sampled)[::211]
    beta, alpha = (r.stages[k].ravel()[pick] for k in ("beta", "alpha"))
    sensor = mi.traverse(setup.scene.sensors()[0])
    sigma_s_I = setup.medium.sigma_s * setup.light.intensity
    got = np.asarray(ins.radiance).T[pick]
    for n, ((i0, i1), (j0, j1), w) in enumerate(_numpy_corners(grid, sl, beta, alpha)):
        idx = [i0 * grid.rows + j0, i0 * grid.rows + j1, i1 * grid.rows + j0, i1 * grid.rows + j1]
        rays = trace_samples(setup.scene, p["frame"], setup.camera, float(sensor["near_clip"]),
                             float(sensor["far_clip"]), grid, sl, mi.UInt32(idx))
        sums = 0.0
        for q in range(4):
            one = integrate(p["frame"], sl, p["rectified"], p["minmax"], p["lowrank"], sigma_s_I,
                            *(mi.Float(np.asarray(v)[q:q + 1]) for v in
                              (rays.beta, rays.alpha, rays.gamma_min, rays.gamma_max)),
                            interpolate=False)
            sums = sums + w[q] * np.array([np.asarray(v)[0] for v in one.sums])
        want = np.asarray(combine(p["frame"], p["lowrank"], sigma_s_I, mi.Float([beta[n]]),
                                  tuple(mi.Float([v]) for v in sums), 1e-6)).ravel()
        np.testing.assert_allclose(got[n], want, rtol=2e-5, atol=1e-7 * got.max())


def test_tolerance_zero_integrates_every_ray(shafts):
    """At tolerance 0 no blend stands for a ray with any lit length to misplace: the image is
    the per-ray render (``sample_spacing=0``) within float32 reordering."""
    setup, r = shafts
    zero = render(setup, Settings(sample_tolerance=0.0))
    per_ray = render(setup, Settings(sample_spacing=0))
    assert "sampled" not in per_ray.stages
    np.testing.assert_allclose(zero.inscatter, per_ray.inscatter, rtol=1e-5,
                               atol=1e-6 * per_ray.inscatter.max())


def test_sampled_close_to_per_ray(shafts):
    """Default settings: in-scatter within 0.1 % of the per-ray render (max over pixels,
    relative to the maximum; measured 0.038 %), relMSE (99th percentile scale) below 1e-7
    (measured 6.5e-8; 6.7e-8 with slices 1.25 pixels apart, 3.3e-8 with them and the
    samples 8 pixels apart at tolerance 0.1, 1.8e-8 with
    the samples' partner-slice walk and 1-pixel even slices, 9.8e-8 with the samples on every
    other slice where two slices are within 1.25 pixels)."""
    setup, r = shafts
    per_ray = render(setup, Settings(sample_spacing=0))
    a, b = r.inscatter, per_ray.inscatter
    assert np.abs(a - b).max() <= 1e-3 * b.max()
    scale = np.percentile(b, 99)
    assert np.mean(((a - b) / scale) ** 2) <= 1e-7
    assert "per-ray integration" in r.skipped


def test_rays_at_the_light_are_integrated(shafts):
    """Rays within HALO_GUARD row spacings of the light (beta = 0: 16-pixel rows make that
    region a few pixels wide) are integrated themselves."""
    setup, _ = shafts
    s = Settings(sample_spacing=16.0)
    r = render(setup, s)
    grid = _grid(setup, r, s)
    beta, sampled = r.stages["beta"], r.stages["sampled"]
    j0 = np.minimum(np.floor(grid.row(beta.astype(np.float64))).astype(int), grid.rows - 2)
    near = beta < HALO_GUARD * (grid.betas[j0 + 1] - grid.betas[j0])
    assert near.sum() >= 2 and not sampled[near].any() and sampled.mean() > 0.3


def test_depth_edges_stay_close_to_per_ray():
    """colonnade (columns against the far wall): where a ray's depth and a 4-neighbour's
    differ by 20 %, the rendered in-scatter is within 0.2 % of the per-ray render (max relative
    to the maximum; measured 0.029 %), and fewer of those rays are interpolated than elsewhere
    (measured 24 % against 70 %)."""
    setup = load_scene(scene_path("colonnade"), res=RES)
    r, per_ray = render(setup), render(setup, Settings(sample_spacing=0))
    depth, sampled = r.stages["depth"], r.stages["sampled"]
    d = np.pad(depth, 1, mode="edge")
    ratio = np.max([d[1:-1, 1:-1] / d[1:-1, :-2], d[1:-1, 1:-1] / d[1:-1, 2:],
                    d[:-2, 1:-1] / d[1:-1, 1:-1], d[2:, 1:-1] / d[1:-1, 1:-1]], axis=0)
    edge = (ratio > 1.2) | (1 / ratio > 1.2)
    assert edge.sum() >= 10 and sampled[edge].mean() < sampled[~edge].mean()
    err = np.abs(r.inscatter - per_ray.inscatter).max(axis=2) / per_ray.inscatter.max()
    assert err[edge].max() <= 2e-3


def test_skips_off_spacing_zero_and_small_images_integrate_every_ray(shafts):
    """Also where the samples would be more than SAMPLE_SHARE of the rays (32 x 32: 68 %)."""
    setup, _ = shafts
    small = load_scene(scene_path("shafts_point"), res=32)
    for st, s in ((setup, Settings(skips=False)), (setup, Settings(sample_spacing=0)),
                  (small, Settings())):
        r = render(st, s)
        assert "sampled" not in r.stages and "per-ray integration" not in r.skipped
    with pytest.raises(ValueError, match="sample_spacing"):
        Settings(sample_spacing=-1)
    with pytest.raises(ValueError, match="sample_tolerance"):
        Settings(sample_tolerance=-0.1)


def _random_cases_against_per_ray(seed: int, count: int):
    """relMSE (per-ray 99th percentile scale) of the sampled render against the per-ray one,
    for ``count`` random stress cases (``stress.random_case``, seed ``seed``) at 160 x 120,
    where sampling is used (cases of the known sigma_t near > 1 class are left out)."""
    rng = np.random.default_rng(seed)
    errors = []
    for _ in range(count):
        case = dataclasses.replace(stress.random_case(rng), width=160, height=120)
        if stress.known_failure(case):
            continue
        setup, s = load_scene(stress.scene_of(case)), stress.settings_of(case)
        a = render(setup, s)
        if "sampled" not in a.stages:
            continue
        b = render(setup, dataclasses.replace(s, sample_spacing=0)).inscatter
        assert np.all(np.isfinite(a.inscatter)) and np.all(a.inscatter >= 0)
        scale = max(float(np.percentile(b, 99)), 1e-30)
        errors.append(float(np.mean(((a.inscatter - b) / scale) ** 2)))
    return errors


def test_random_cases_close_to_per_ray():
    """8 random cases: within relMSE 1e-4 of the per-ray render (the slow test runs 60)."""
    errors = _random_cases_against_per_ray(1, 8)
    assert len(errors) >= 4 and max(errors) <= 1e-4, errors


@pytest.mark.slow
def test_random_cases_close_to_per_ray_slow():
    """40 random cases of seed 1 and 60 of seed 2 (measured: 32 and 37 of them sampled, max
    relMSE 4.6e-6 and 3.4e-6 at the defaults, 11 pixels and tolerance 0.15; in earlier
    versions 3.5e-5 and 1.4e-5 at 8 pixels, 1.7e-5 and 1.5e-5 at 4; 1.2e-4 before the value
    and kernel-rate checks: a dense medium near the light)."""
    errors = _random_cases_against_per_ray(1, 40) + _random_cases_against_per_ray(2, 60)
    assert len(errors) >= 50 and max(errors) <= 1e-4, max(errors)
