"""epi_scatter.envelope: the table-error figure against the oracle, its quadrature against the
brute-force t-quadrature, and the "table error" warning: it bites on settings and scenes
outside the envelope and stays silent at the defaults (the bundled scenes:
tests/test_accuracy.py)."""
import math

import numpy as np
import pytest

from conftest import camera_dict, point_light, scene_dict, setup_of
from epi_scatter import Settings, envelope, render
from validation.oracle import inscatter_brute_force, render_oracle


def test_floored_relmse():
    ref = np.array([[1.0, 2.0, 0.0, np.nan]])
    assert envelope.floored_relmse(ref.copy(), ref) == 0.0
    S = np.percentile([1.0, 2.0, 0.0], 99)
    want = np.mean([0.01 / (1 + 0.01 * S * S), 0.0, 0.04 / (0.01 * S * S)])
    got = envelope.floored_relmse(np.array([[1.1, 2.0, 0.2, 5.0]]), ref)
    assert got == pytest.approx(want, rel=1e-12)          # the NaN reference left out
    assert envelope.floored_relmse(np.array([[np.inf, 2.0, 0.0, 0.0]]), ref) == math.inf
    tiny = np.full((1, 3), 1e-39)                          # below float32's normal range
    assert envelope.floored_relmse(np.zeros((1, 3)), tiny) == 0.0


def test_unshadowed_matches_brute_force(rng):
    """``unshadowed`` (graded Gauss-Legendre) against ``inscatter_brute_force`` (20000 steps)
    on rays toward, past and away from the light, a finite and an infinite end."""
    C, L = np.zeros(3), np.array([0.3, 0.8, -2.0])
    w = rng.normal(size=(6, 3))
    w[0] = L / np.linalg.norm(L) + [0.01, 0, 0]
    w /= np.linalg.norm(w, axis=1)[:, None]
    t0 = np.full(6, 0.01)
    t1 = np.array([3.0, 5.0, 1.0, 7.0, 2.0, 4.0])
    sig_t, sig_s, I, g = np.array([0.4, 0.6, 0.9]), np.array([0.3, 0.5, 0.7]), 10.0, 0.6
    got = envelope.unshadowed(C, L, w, t0, t1, sig_s * I, sig_t, g)
    for i in range(6):
        want = inscatter_brute_force(C + t0[i] * w[i], w[i], t1[i] - t0[i], L, np.full(3, I),
                                     sig_t, sig_s, g, n=20_000)
        assert got[:, i] == pytest.approx(np.asarray(want), rel=1e-4)
    sky = envelope.unshadowed(C, L, w[1:2], t0[:1], np.array([np.inf]), sig_s * I, sig_t, g)
    far = envelope.unshadowed(C, L, w[1:2], t0[:1], np.array([60.0]), sig_s * I, sig_t, g)
    assert sky[:, 0] == pytest.approx(far[:, 0], rel=1e-9)   # exp(-sigma_t 60) is nothing


def _fog(sigma_t, g=0.0, near_clip=None, light=(0.8, 1.2, 0.0), res=12):
    cam = camera_dict((0, 0, 6), (0, 0, 0), fov=50, width=res, height=res, sigma_t=sigma_t,
                      albedo=0.8, g=g, near_clip=near_clip)
    return setup_of(scene_dict(cam, point_light(light, 10.0)))


def _floored_against_oracle(result, setup):
    """The image's in-scatter floored relMSE (``envelope.floored_relmse``) against the oracle;
    with no occluder and at most SAMPLE_RAYS rays it is what the figure measures."""
    ref = render_oracle(setup, steps=2048, shadow_epsilon=0.0).inscatter
    ours, ref = (np.moveaxis(a.astype(np.float64), -1, 0).reshape(3, -1)
                 for a in (result.inscatter, ref))
    return envelope.floored_relmse(ours, ref)


@pytest.mark.parametrize("sigma_t, near_clip, light, settings", [
    (1.0, None, (0.8, 1.2, 0.0), Settings(rank=1)),            # a separable kernel
])
def test_table_error_bites(sigma_t, near_clip, light, settings):
    """Settings or a medium outside the envelope warn, naming a figure that is the image's
    relMSE against the oracle within 5 % (a separable kernel; the near-clip cases that still
    warn are in tests/test_pipeline.py); thin fog at the defaults does not warn."""
    setup = _fog(sigma_t, near_clip=near_clip, light=light)
    r = render(setup, settings)
    assert "table error" in r.warnings, r.warnings
    named = float(r.warnings["table error"].split("relMSE of ")[1].split()[0])
    want = _floored_against_oracle(r, setup)
    assert want > 10 * envelope.TABLE_RELMSE
    assert named == pytest.approx(want, rel=0.05)
    quiet = render(_fog(1.0, light=light), Settings())
    assert "table error" not in quiet.warnings, quiet.warnings


def test_a_thick_medium_in_front_of_the_near_clip_is_quiet_and_right():
    """sigma_t near = 10 at the defaults: the tables' rows start at the near clip
    (``lowrank.Start``), so nothing amplifies their error: no warning, and the image is within
    the README's 2e-4 of the oracle (it was 0.23, and warned, when the render multiplied the
    tables by exp(sigma_t start))."""
    setup = _fog(200.0, near_clip=0.05, light=(0.0, 0.01, 5.99))
    r = render(setup, Settings())
    assert "table error" not in r.warnings, r.warnings
    assert _floored_against_oracle(r, setup) <= envelope.TABLE_RELMSE
