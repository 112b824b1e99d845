"""epi_scatter.epipolar: frame, view angles, gamma, light rays and the screen's slices, each
checked against a numpy brute force (float64 vectors, every camera ray of the film)."""
import math

import epi_scatter  # noqa: F401  (selects LLVM before drjit/mitsuba)
import mitsuba as mi
import numpy as np
import pytest

from conftest import (camera_dict, camera_directions, film_grid, film_point_direction,
                      point_light, scene_dict, setup_of, slice_coordinate, to_np, to_vec3)
from epi_scatter.epipolar import (MIN_DISTANCE, TWO_PI, Slices, cone_gammas, gamma_at,
                                  hidden_arcs, hidden_rays, light_direction, make_frame,
                                  screen_slices, view_angles)


def random_unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


# ------------------------------------------------------------------------------------------
# Frame and angles
# ------------------------------------------------------------------------------------------
def test_frame_orthonormal(rng):
    for _ in range(20):
        C, L = rng.normal(size=3) * 5, rng.normal(size=3) * 5
        f = make_frame(C, L)
        assert f.D == pytest.approx(np.linalg.norm(L - C), rel=1e-12)
        np.testing.assert_allclose(f.a, (L - C) / f.D, atol=1e-12)
        M = np.stack([f.a, f.e1, f.e2])
        np.testing.assert_allclose(M @ M.T, np.eye(3), atol=1e-6)
        assert abs(np.linalg.det(M)) == pytest.approx(1.0, abs=1e-6)


def test_frame_camera_at_light_falls_back_to_forward():
    f = make_frame([1.0, 2.0, 3.0], [1.0, 2.0, 3.0 + MIN_DISTANCE / 10], forward=(0, 0, 2))
    np.testing.assert_allclose(f.a, [0, 0, 1])
    assert 0 <= f.D < MIN_DISTANCE
    M = np.stack([f.a, f.e1, f.e2])
    np.testing.assert_allclose(M @ M.T, np.eye(3), atol=1e-6)


def test_view_angles_reconstruct_direction(rng):
    f = make_frame(rng.normal(size=3), rng.normal(size=3) + 4)
    w = random_unit(rng, 2000)
    w[:3] = [f.a, -f.a, f.e1]                     # beta = 0, pi, pi/2 exactly
    beta, alpha = (to_np(x) for x in view_angles(f, to_vec3(w)))
    pi32 = math.pi + 1e-6                          # float32(pi) > pi
    assert np.all((beta >= 0) & (beta <= pi32)) and np.all(np.abs(alpha) <= pi32)
    e = np.cos(alpha)[:, None] * f.e1 + np.sin(alpha)[:, None] * f.e2
    rec = np.cos(beta)[:, None] * f.a + np.sin(beta)[:, None] * e
    np.testing.assert_allclose(rec, w, atol=2e-5)
    # brute force: the angle to the axis by vector algebra
    ref_beta = np.arctan2(np.linalg.norm(np.cross(w, f.a), axis=1), w @ f.a)
    np.testing.assert_allclose(beta, ref_beta, atol=1e-3)     # acos in float32 near 0, pi
    mid = (ref_beta > 0.05) & (ref_beta < math.pi - 0.05)
    np.testing.assert_allclose(beta[mid], ref_beta[mid], atol=2e-6)


def test_gamma_at_matches_geometry_and_inverse(rng):
    D = 3.7
    beta = rng.uniform(0.01, math.pi - 0.01, 4000)
    t = rng.uniform(0.0, 40.0, beta.size) * rng.choice([0.01, 1.0], beta.size)
    g = to_np(gamma_at(mi.Float(beta), mi.Float(t), D))
    assert np.all((g >= 0) & (g < math.pi - beta + 1e-6))
    # brute force: the angle at L between L->C and L->X, X = C + t w (C = 0, a = +z)
    w = np.stack([np.sin(beta), np.zeros_like(beta), np.cos(beta)], 1)
    X, L = t[:, None] * w, np.array([0, 0, D])
    u, v = -L, X - L
    ref = np.arctan2(np.linalg.norm(np.cross(u, v), axis=1), v @ u)
    np.testing.assert_allclose(g, ref, atol=2e-6)
    # the inverse t = D sin(gamma) / sin(beta + gamma) (away from beta + gamma ~ pi)
    ok = np.sin(beta + g) > 0.05
    np.testing.assert_allclose(D * np.sin(g[ok]) / np.sin(beta[ok] + g[ok]), t[ok],
                               rtol=1e-3, atol=1e-4)


def test_gamma_at_infinity():
    beta = np.linspace(0.0, math.pi, 17)
    g = to_np(gamma_at(mi.Float(beta), mi.Float(np.full(17, np.inf)), 2.0))
    np.testing.assert_allclose(g, math.pi - beta, atol=1e-6)


def test_light_direction_unit_angle_and_plane(rng):
    f = make_frame([0.3, -1, 2], [2, 1, -1])
    alpha = rng.uniform(-math.pi, math.pi, 3000)
    gamma = rng.uniform(0, math.pi, 3000)
    d = to_np(light_direction(f, mi.Float(alpha), mi.Float(gamma)))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    ang = np.arctan2(np.linalg.norm(np.cross(d, -f.a), axis=1), d @ -f.a)
    np.testing.assert_allclose(ang, gamma, atol=1e-5)
    # the light ray lies in the half plane of slice alpha, where it meets the view ray
    beta = rng.uniform(0.05, math.pi - 0.05, 3000)
    gamma = rng.uniform(0, 1, 3000) * (math.pi - beta) * 0.98
    d = to_np(light_direction(f, mi.Float(alpha), mi.Float(gamma)))
    e = np.cos(alpha)[:, None] * f.e1 + np.sin(alpha)[:, None] * f.e2
    w = np.cos(beta)[:, None] * f.a + np.sin(beta)[:, None] * e
    s = np.sin(beta + gamma)
    t, dl = f.D * np.sin(gamma) / s, f.D * np.sin(beta) / s
    np.testing.assert_allclose(f.C + t[:, None] * w, f.L + dl[:, None] * d,
                               atol=2e-5 * (1 + t.max()))


# ------------------------------------------------------------------------------------------
# Screen slices
# ------------------------------------------------------------------------------------------
W, H = 40, 24     # non-square on purpose: fov is along x


def _setup_with_light(light_pos, fov=50.0, origin=(0.0, 1.0, 4.0), target=(0.3, 0.5, 0.0),
                      up=(0, 1, 0), width=W, height=H):
    return setup_of(scene_dict(camera_dict(origin, target, up=up, fov=fov, width=width,
                                           height=height), point_light(light_pos)))


def _base_camera():
    return _setup_with_light([0.0, 3.0, 0.0]).camera


def _film_dense(cam, k=4):
    """Film positions: a k-times finer grid than the pixels, borders included."""
    u, v = np.meshgrid(np.linspace(0, 1, k * cam.width + 1), np.linspace(0, 1, k * cam.height + 1))
    return u.ravel(), v.ravel()


def _check_cover(setup, expect_full):
    cam = setup.camera
    frame = make_frame(cam.origin, setup.light.position)
    sl = screen_slices(frame, cam, setup.scene.sensors()[0], count=None)
    assert bool(sl.full_circle) is expect_full
    assert sl.count >= 16 and np.all(np.diff(sl.knots) > 0)
    width = sl.width
    for u, v in (film_grid(cam.width, cam.height), _film_dense(cam)):
        d = camera_directions(cam, u, v)
        beta = np.arccos(np.clip(d @ frame.a, -1, 1))
        alpha = np.arctan2(d @ frame.e2, d @ frame.e1)
        # brute force: position of alpha inside the arc [alpha0, alpha0 + width]
        rel = np.mod(alpha - sl.alpha0, TWO_PI)
        if not expect_full:
            rel = np.where(rel > 0.5 * (TWO_PI + width), rel - TWO_PI, rel)
            assert rel.min() >= 0 and rel.max() <= width, "pixel outside the covered arc"
        s = to_np(sl.coordinate(mi.Float(alpha)))
        assert s.min() >= -0.5 - 1e-4 and s.max() <= sl.count - 0.5 + 1e-4
        np.testing.assert_allclose(s, slice_coordinate(sl, alpha), atol=2e-3)
        lo, hi = sl.beta_range
        assert lo <= beta.min() + 1e-6 and beta.max() <= hi + 1e-6
    if expect_full:
        assert sl.alpha0 == pytest.approx(-math.pi) and width == pytest.approx(TWO_PI)
    else:
        # tight: the arc is the alphas' range plus the small margin
        srt = np.sort(alpha)
        gaps = np.diff(np.concatenate([srt, srt[:1] + TWO_PI]))
        assert width <= TWO_PI - gaps.max() + 0.01
        assert sl.beta_range[0] >= beta.min() - 0.01 and sl.beta_range[1] <= beta.max() + 0.01
    return frame, sl, alpha


@pytest.mark.parametrize("uv", [(0.5, 0.5), (0.97, 0.45), (0.02, 0.97), (0.3, 0.04)])
def test_light_on_screen_is_full_circle(uv):
    cam = _base_camera()
    L = cam.origin + 6.0 * film_point_direction(cam, *uv)
    frame, sl, _ = _check_cover(_setup_with_light(L), expect_full=True)
    assert sl.beta_range[0] == 0.0


@pytest.mark.parametrize("uv", [(0.5, 0.5), (0.9, 0.2), (0.05, 0.6)])
def test_light_behind_camera_antiepipole_on_screen_is_full_circle(uv):
    cam = _base_camera()
    L = cam.origin - 3.0 * film_point_direction(cam, *uv)
    frame, sl, _ = _check_cover(_setup_with_light(L), expect_full=True)
    assert sl.beta_range[1] == math.pi


@pytest.mark.parametrize("uv,behind", [((1.06, 0.5), False), ((0.5, -0.1), False),
                                       ((2.5, 1.8), False), ((1.3, 0.5), True),
                                       ((0.5, 1.2), True)])
def test_light_off_screen_is_an_arc(uv, behind):
    cam = _base_camera()
    L = cam.origin + (-3.0 if behind else 6.0) * film_point_direction(cam, *uv)
    frame, sl, _ = _check_cover(_setup_with_light(L), expect_full=False)
    assert sl.width < math.pi + 0.01     # a convex screen seen from outside


def test_light_perpendicular_to_view_is_an_arc():
    # light exactly to the side (parallel to the film): no epipole on the film plane
    _check_cover(_setup_with_light([5.0, 1.0, 4.0], origin=(0, 1, 4), target=(0, 1, 0)),
                 expect_full=False)


def test_arc_wrapping_across_pi():
    """The camera looks at alpha = pi (the branch cut of atan2) with the light off screen."""
    C, L = np.array([0.0, 1.0, 4.0]), np.array([1.0, 2.5, -1.0])
    frame = make_frame(C, L)
    b0 = math.radians(60)
    w0 = math.cos(b0) * frame.a - math.sin(b0) * frame.e1      # alpha = pi
    up = frame.a - (frame.a @ w0) * w0
    setup = _setup_with_light(L, fov=30.0, origin=C, target=C + w0, up=up)
    _, sl, alpha = _check_cover(setup, expect_full=False)
    assert alpha.min() < -3.0 and alpha.max() > 3.0          # the screen straddles +-pi
    assert sl.alpha0 < math.pi < sl.alpha0 + sl.width


def test_slices_alphas_and_coordinate():
    sl = Slices.even(8, -1.0, 2.0, False, (0.1, 0.5))
    np.testing.assert_allclose(sl.alphas, -1.0 + (np.arange(8) + 0.5) * 0.25)
    np.testing.assert_allclose(to_np(sl.coordinate(mi.Float(sl.alphas))), np.arange(8), atol=1e-5)
    np.testing.assert_allclose(to_np(sl.coordinate(mi.Float(sl.alphas + TWO_PI))), np.arange(8),
                               atol=1e-4)
    np.testing.assert_allclose(to_np(sl.alpha(mi.UInt32([0, 7]))), sl.alphas[[0, 7]], atol=1e-6)


@pytest.mark.parametrize("full", [False, True])
def test_uneven_slices_alphas_and_coordinate(rng, full):
    """Knots of random density: the slice angles invert F, ``coordinate`` is the numpy
    piecewise-linear F (also just outside an arc)."""
    K, count = 16, 50
    dens = rng.uniform(0.2, 1.0, K)
    knots = np.concatenate([[0.0], np.cumsum(dens)]) * (count / dens.sum())
    width = TWO_PI if full else 2.5
    sl = Slices(count, -1.0, width, full, (0.1, 0.5), knots)
    got = to_np(sl.coordinate(mi.Float(sl.alphas)))
    np.testing.assert_allclose(got, np.arange(count), atol=2e-4)
    alpha = -1.0 + rng.uniform(-0.05, 1.05, 2000) * width
    np.testing.assert_allclose(to_np(sl.coordinate(mi.Float(alpha))), slice_coordinate(sl, alpha),
                               atol=2e-4)


def test_slices_index_wraps_and_clamps():
    n = 10
    i = mi.Int32([-21, -11, -10, -1, 0, 3, 9, 10, 11, 25])
    full = Slices.even(n, -math.pi, TWO_PI, True, (0.0, 1.0))
    arc = Slices.even(n, 0.0, 0.1 * n, False, (0.2, 1.0))
    assert list(to_np(full.index(i)).astype(int)) == [9, 9, 0, 9, 0, 3, 9, 0, 1, 5]
    assert list(to_np(arc.index(i)).astype(int)) == [0, 0, 0, 0, 0, 3, 9, 9, 9, 9]


@pytest.mark.parametrize("n", [1, 2, 3, 10, 64, 134, 145])
def test_slices_index_wraps_brute_force(n):
    i = np.arange(-3 * n - 2, 3 * n + 3)
    full = Slices.even(n, -math.pi, TWO_PI, True, (0.0, 1.0))
    arc = Slices.even(n, 0.0, 0.1 * n, False, (0.2, 1.0))
    assert np.array_equal(to_np(full.index(mi.Int32(i))).astype(int), np.mod(i, n))
    assert np.array_equal(to_np(arc.index(mi.Int32(i))).astype(int), np.clip(i, 0, n - 1))


# float32: k n * (1 / n) < k for these n (41, 47, 55, 61, 82, ... 13 % of all counts, k = 1)
@pytest.mark.parametrize("n", [41, 194, 1000])               # 1000: index(-3000) == 1000
def test_slices_index_wraps_float32_trap(n):
    i = np.arange(-3 * n - 2, 3 * n + 3)
    full = Slices.even(n, -math.pi, TWO_PI, True, (0.0, 1.0))
    assert np.array_equal(to_np(full.index(mi.Int32(i))).astype(int), np.mod(i, n))


def test_auto_slices_grow_with_resolution(scene_path):
    """Halving the spacing or doubling the resolution at most doubles the count (plus rounding);
    at least 1.6x (measured 1.76-1.83x: finer bins follow the screen's needs more closely).
    Below ``MIN_FILM`` pixels across the slices keep the angular spacing of a MIN_FILM film
    (a shadow narrower than the slices' spacing falls between them whatever the image size):
    16 and 32 pixels give the count of MIN_FILM within 10 %."""
    from epi_scatter.epipolar import MIN_FILM
    from epi_scatter.scene import load_scene
    counts = {}
    for res in (16, 32, MIN_FILM, 2 * MIN_FILM, 4 * MIN_FILM):
        s = load_scene(scene_path("open_fog"), res=res)
        f = make_frame(s.camera.origin, s.light.position)
        counts[res] = screen_slices(f, s.camera, s.scene.sensors()[0], None).count
        if res == 2 * MIN_FILM:
            fine = screen_slices(f, s.camera, s.scene.sensors()[0], None, spacing=0.5).count
            assert 1.6 * counts[res] <= fine <= 2 * counts[res] + 2
    for res in (MIN_FILM, 2 * MIN_FILM):
        assert 1.6 * counts[res] <= counts[2 * res] <= 2 * counts[res] + 2
    for res in (16, 32):
        assert abs(counts[res] - counts[MIN_FILM]) <= 0.1 * counts[MIN_FILM]


def _slice_density(setup, spacing):
    """Brute force: |grad s| (slices per pixel) at every pixel centre (H-1 x W-1), s the
    numpy slice coordinate (``slice_coordinate``); neighbouring slices are ``1 / density``
    pixels apart there."""
    cam = setup.camera
    frame = make_frame(cam.origin, setup.light.position)
    sl = screen_slices(frame, cam, setup.scene.sensors()[0], None, spacing=spacing)
    u, v = film_grid(cam.width, cam.height)
    d = camera_directions(cam, u, v)
    s = slice_coordinate(sl, np.arctan2(d @ frame.e2, d @ frame.e1)).reshape(cam.height,
                                                                             cam.width)
    n = sl.count
    wrap = (lambda x: (x + n / 2) % n - n / 2) if sl.full_circle else (lambda x: x)  # noqa: E731
    gx = wrap(np.diff(s, axis=1))[:-1, :]
    gy = wrap(np.diff(s, axis=0))[:, :-1]
    return np.hypot(gx, gy), sl


def _min_slice_density(setup, spacing):
    density, sl = _slice_density(setup, spacing)
    return float(density.min()), sl


def _needed(cam):
    """Slices per pixel that ``auto_slices`` must place at spacing 1: one, or more on a film
    under MIN_FILM pixels across (the angular spacing of a MIN_FILM film)."""
    from epi_scatter.epipolar import MIN_FILM
    return max(1.0, MIN_FILM / max(cam.width, cam.height))


@pytest.mark.parametrize("uv,fov", [((0.5, 0.5), 50), ((0.9, 0.2), 50), ((1.4, 0.5), 50),
                                    ((0.95, 0.1), 120), ((0.5, 1.5), 120)])
def test_auto_slices_spacing_guarantee(uv, fov):
    """``auto_slices``: neighbouring slices at most ``spacing`` pixels apart everywhere
    (measured: least density 1.03-1.08 slices per pixel)."""
    cam = _setup_with_light([0.0, 3.0, 0.0], fov=fov).camera
    L = cam.origin + 6.0 * film_point_direction(cam, *uv)
    density, sl = _min_slice_density(_setup_with_light(L, fov=fov), spacing=1.0)
    assert density >= 0.95, f"slices {1 / density:.2f} px apart with {sl.count} slices"


@pytest.mark.parametrize("uv", [(0.5, 0.5), (0.9, 0.2), (1.4, 0.5), (3.0, 3.0)])
def test_auto_slices_not_wasteful(uv):
    """Measured least density (slices per pixel where they are sparsest, over those needed:
    ``_needed``): 1.01-1.03 at 40x24; along the border, where each slice needs its spacing,
    the median density at 64x64 is 1.03-1.07 (before MIN_FILM, at one slice per pixel:
    1.03-1.05 and 1.09-1.18; even slices with the same least density: 1.19-1.47)."""
    cam = _base_camera()
    L = cam.origin + 6.0 * film_point_direction(cam, *uv)
    density, sl = _min_slice_density(_setup_with_light(L), spacing=1.0)
    density /= _needed(cam)
    assert density <= 3.0, f"{density:.1f}x more slices than needed ({sl.count})"
    big = _setup_with_light(L, width=64, height=64)
    d, sl = _slice_density(big, spacing=1.0)
    ring = np.concatenate([d[0], d[-1], d[:, 0], d[:, -1]]) / _needed(big.camera)
    assert np.median(ring) <= 1.25, f"median {np.median(ring):.2f} slices per pixel on the border"


@pytest.mark.parametrize("z", [4.0, 3.9])
def test_auto_slices_light_beside_the_camera(z):
    setup = _setup_with_light([5.0, 1.0, z], origin=(0, 1, 4), target=(0, 1, 0))
    density, sl = _min_slice_density(setup, spacing=1.0)
    density /= _needed(setup.camera)
    assert density <= 3.0, f"{density:.1f}x more slices than needed ({sl.count})"


def test_auto_slices_random_placements():
    """24 random cameras and lights (fov 20-120 deg, 8-48 px, the light at a random film point
    in front of or behind the camera, near or far): every pixel's slice coordinate lies on the
    slices, and neighbours are at most ~1 pixel apart (measured least density 0.997 over 60
    such placements, seed 5)."""
    rng = np.random.default_rng(5)
    for _ in range(24):
        fov = float(rng.uniform(20, 120))
        uv = tuple(rng.uniform(-2, 3, 2))
        w, h = int(rng.integers(8, 49)), int(rng.integers(8, 49))
        cam = _setup_with_light([0.0, 3.0, 0.0], fov=fov, width=w, height=h).camera
        L = cam.origin + float(rng.choice([-6.0, 0.5, 6.0, 30.0])) * film_point_direction(cam, *uv)
        setup = _setup_with_light(L, fov=fov, width=w, height=h)
        density, sl = _slice_density(setup, spacing=1.0)
        assert density.min() >= 0.95, (fov, uv, w, h, sl.count, density.min())
        frame = make_frame(setup.camera.origin, setup.light.position)
        u, v = film_grid(w, h)
        d = camera_directions(setup.camera, u, v)
        s = to_np(sl.coordinate(mi.Float(np.arctan2(d @ frame.e2, d @ frame.e1))))
        assert s.min() >= -0.5 - 1e-3 and s.max() <= sl.count - 0.5 + 1e-3


def test_cone_gammas_hold_the_cone_and_touch_it():
    """``cone_gammas``: every light ray (alpha, gamma) within the cone has gamma in [lo, hi]
    (random frames, axes, half-angles up to 3 rad); where [lo, hi] ends inside (0, pi) its end
    rays lie on the cone's surface (the interval is no wider than the cone)."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        frame = make_frame(rng.normal(size=3), rng.normal(size=3))
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        half = float(rng.uniform(0.05, 3.0))
        alpha = mi.Float(rng.uniform(-np.pi, np.pi, 500))
        gamma = mi.Float(rng.uniform(0, np.pi, 500))
        d = np.asarray(light_direction(frame, alpha, gamma), np.float64).reshape(3, -1).T
        lo, hi = (np.asarray(v, np.float64) for v in cone_gammas(frame, alpha, axis, half))
        g = np.asarray(gamma, np.float64)
        inside = d @ axis >= np.cos(half)
        assert np.all((g[inside] >= lo[inside] - 1e-5) & (g[inside] <= hi[inside] + 1e-5))
        for end in (lo, hi):
            interior = (end > 1e-3) & (end < np.pi - 1e-3) & (lo <= hi)
            e = np.asarray(light_direction(frame, alpha, mi.Float(end)), np.float64)
            cos = e.reshape(3, -1).T @ axis
            assert np.allclose(cos[interior], np.cos(half), atol=1e-4)


# ------------------------------------------------------------------------------------------
# Shapes between slices
# ------------------------------------------------------------------------------------------
class _Boxes:
    """A scene stand-in: ``shapes()`` with their ``bbox()``, boxes of half-size ``h`` around
    the points ``centres``."""
    def __init__(self, centres, h):
        self._shapes = [type("Box", (), {"bbox": lambda self, c=c: mi.ScalarBoundingBox3f(
            mi.ScalarPoint3f(*(c - h)), mi.ScalarPoint3f(*(c + h)))})() for c in centres]

    def shapes(self):
        return self._shapes


def test_hidden_arcs_are_the_boxes_between_slices():
    """Around the axis C -> L, a small box at the azimuth alpha of the frame: hidden when no
    slice angle lies in its arc of azimuths (between two slices, or between the screen's edge
    and the first slice of an arc), not when one does, when it lies off the screen's arc, or
    when the axis line runs through it (every azimuth); its arc holds the box's corners, and
    ``hidden_rays`` marks the view rays of those azimuths only."""
    frame = make_frame(np.zeros(3), np.array([0.0, 0.0, 10.0]))

    def at(alpha, r=5.0, z=3.0):
        return r * (np.cos(alpha) * frame.e1 + np.sin(alpha) * frame.e2) + np.array([0, 0, z])
    circle = Slices.even(8, 0.0, TWO_PI, True, (0.0, math.pi))     # slices at (i + 0.5) pi / 4
    h = np.array([0.05, 0.05, 0.05])
    arcs = hidden_arcs(frame, circle, _Boxes([at(0.0), at(math.pi / 8), at(2.0)], h))
    assert len(arcs) == 2                       # at 0 and at 2.0; pi / 8 holds a slice
    corner_alphas = []
    for c in (at(0.0), at(2.0)):
        d = np.array([[c[i] + s * h[i] for i in range(3)] for s in (-1, 1)])   # two corners
        corner_alphas.append(np.arctan2(d @ frame.e2, d @ frame.e1) % TWO_PI)
    for (start, width), alphas in zip(sorted(arcs, key=lambda a: (a[0] + 1) % TWO_PI),
                                      corner_alphas):
        assert all((a - start + 1e-6) % TWO_PI <= width + 2e-6 for a in alphas)   # float32 box
        assert width < math.pi / 4
    assert not len(hidden_arcs(frame, circle, _Boxes([np.array([0.0, 0.0, 5.0])], h)))
    screen = Slices.even(4, 0.0, 1.0, False, (0.0, math.pi))       # slices at 0.125 ... 0.875
    arcs = hidden_arcs(frame, screen, _Boxes([at(0.06), at(0.5), at(2.5)], h / 10))
    assert len(arcs) == 2                       # 0.06: before the first slice; 0.5: between
    alpha = mi.Float(np.array([0.06, 0.5, 0.3, 2.5], np.float32))
    assert to_np(hidden_rays(frame, screen, _Boxes([at(0.06), at(0.5), at(2.5)], h / 10),
                             alpha)).tolist() == [True, True, False, False]
    assert hidden_rays(frame, screen, _Boxes([at(0.375)], h / 10), alpha) is None   # a slice
