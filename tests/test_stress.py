"""Stress suite (issue 6): named degenerate cases, float32 geometry against float64, corrupt
stage inputs, and the property-based random cases of ``epi_scatter.stress``."""
import math

import epi_scatter  # noqa: F401  (selects LLVM before drjit/mitsuba)
import numpy as np
import pytest

from conftest import camera_dict, point_light, scene_dict, setup_of, to_np, to_vec3
from epi_scatter import Settings, render
from epi_scatter.epipolar import BETA_GAP, gamma_at, make_frame, view_angles
from validation.oracle import inscatter_brute_force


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
    """The 0/0 limit of DESIGN §2: the light right behind the camera, the centre pixel of an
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
