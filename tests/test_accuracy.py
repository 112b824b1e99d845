"""validation.accuracy: the regression check of the default test run. Every bundled scene at
the committed references' 256^2 with default settings against its pixel-centre oracle: within
its thresholds, and within ``DRIFT`` of the committed record ``reports/accuracy.json`` (slow
drift below the thresholds fails too), without a warning (``Result.warnings``: the defaults
are inside the validated envelope); the check is shown to bite on broken settings."""
import pytest

from conftest import SCENE_STEMS
from epi_scatter import Settings
from validation import accuracy
from validation.accuracy import DRIFT, recorded, regressions


def compare_scene(stem, settings=None):
    """One render, the thresholds' metrics only (FLIP alone is 1.5 s a term at 256^2)."""
    return accuracy.compare_scene(stem, settings, repeats=0, measures=("relmse", "flip"))


@pytest.mark.parametrize("stem", SCENE_STEMS)
def test_bundled_scene_within_thresholds_and_its_record(stem):
    record = recorded(stem)
    assert record is not None, f"{stem}: no row in reports/accuracy.json (epi-scatter accuracy)"
    row = compare_scene(stem)
    assert row["resolution"] == "256x256"
    assert not regressions(row, record), regressions(row, record)
    assert row["warnings"] == [], row["warnings"]     # within the envelope: no warning


def test_the_figure_sees_a_beam_between_slices():
    """sun_behind at 16-pixel slices x 32 samples: one of its thin beams lies wholly between
    two slices, so the rectified map lacks its shadow, which holds nearly all of the image's
    error (in-scatter relMSE about 0.11). The check samples the rays of the beam's azimuths
    (``epipolar.hidden_arcs``) and weighs each against the reference, as the relMSE does, so
    "visibility error" names a figure within a factor 2 of the real one (0.0054 before)."""
    row = compare_scene("sun_behind", Settings(slice_spacing=16.0, gamma_samples=32))
    real = row["inscatter"]["relmse"]
    assert real > 0.05 and "visibility error" in row["warnings"]
    assert real / 2 <= row["visibility_figure"] <= 2 * real, (row["visibility_figure"], real)


def test_the_check_bites():
    """shafts_point with 8 slices crosses its thresholds; with slices 4 pixels apart it stays
    below them but its relMSE is twice the record (measured 7.5e-6 against 3.6e-6): both fail."""
    record = recorded("shafts_point")
    coarse = regressions(compare_scene("shafts_point", Settings(slices=8)), record)
    assert any("> threshold" in p for p in coarse), coarse
    drift = regressions(compare_scene("shafts_point", Settings(slice_spacing=4.0)), record)
    assert drift and all(f"> {1 + DRIFT:g} x the record" in p for p in drift), drift
