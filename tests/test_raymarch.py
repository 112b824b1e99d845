"""The ray-marching peer against the oracle: it converges with steps, equiangular beats uniform."""
import numpy as np
import pytest

from epi_scatter import load_scene, render
from epi_scatter.raymarch import render_raymarch
from validation import metrics
from validation.oracle import render_oracle

from conftest import SCENE_DIR


@pytest.fixture(scope="module")
def shafts():
    setup = load_scene(SCENE_DIR / "shafts_point.xml", res=32)
    return setup, render_oracle(setup, steps=2048, subpixels=1)


def test_converges_to_the_oracle(shafts):
    setup, ref = shafts
    err = [metrics.compute("relmse", ref.inscatter, render_raymarch(setup, n, 1024)[1])
           for n in (8, 32, 128)]
    assert err[0] > err[1] > err[2], err
    assert err[2] < 1e-3, err


def test_equiangular_beats_uniform(shafts):
    setup, ref = shafts
    eq = metrics.compute("relmse", ref.inscatter, render_raymarch(setup, 32, 1024)[1])
    uni = metrics.compute("relmse", ref.inscatter, render_raymarch(setup, 32, 1024, "uniform")[1])
    assert eq < uni / 4, (eq, uni)


def test_surface_term_is_the_pipelines(shafts):
    setup, ref = shafts
    img, ins, _ = render_raymarch(setup, 4, 64)
    np.testing.assert_allclose(img - ins, render(setup).surface, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(img - ins, ref.surface, rtol=1e-3, atol=1e-6)   # float32 vs 64


def test_bad_placement(shafts):
    with pytest.raises(ValueError, match="supported: equiangular, uniform"):
        render_raymarch(shafts[0], 4, 64, "random")


@pytest.mark.parametrize("stem", ["facing_light", "chromatic_back"])
def test_anisotropic_phase_matches_the_oracle(stem):
    """Forward (g = 0.6) and backward (g = -0.4) HG: the deviation angle is measured between
    the light's travel direction and -w (a mirrored phase gave relMSE ~0.1 on facing_light)."""
    setup = load_scene(SCENE_DIR / f"{stem}.xml", res=32)
    ref = render_oracle(setup, steps=1024, subpixels=1)
    err = metrics.compute("relmse", ref.inscatter, render_raymarch(setup, 128, 1024)[1])
    assert err < 2e-3, err


def test_sun_mode_converges_to_the_oracle():
    """The sun: uniform steps over the fog segment, the orthographic sun map, exact sun path;
    converges to the oracle (its own sun quadrature) on sun_room."""
    from validation.oracle import load_setup as oracle_setup
    path = str(SCENE_DIR / "sun_room.xml")
    ref = render_oracle(oracle_setup(path, res=32), steps=2048)
    setup = load_scene(path, res=32)
    err = [metrics.compute("relmse", ref.inscatter, render_raymarch(setup, n, 1024)[1])
           for n in (8, 64, 512)]
    assert err[0] > err[1] > err[2], err
    assert err[2] < 1e-3, err
