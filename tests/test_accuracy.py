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


def test_the_check_bites():
    """shafts_point with 8 slices crosses its thresholds; with slices 4 pixels apart it stays
    below them but its relMSE is twice the record (measured 7.5e-6 against 3.6e-6): both fail."""
    record = recorded("shafts_point")
    coarse = regressions(compare_scene("shafts_point", Settings(slices=8)), record)
    assert any("> threshold" in p for p in coarse), coarse
    drift = regressions(compare_scene("shafts_point", Settings(slice_spacing=4.0)), record)
    assert drift and all(f"> {1 + DRIFT:g} x the record" in p for p in drift), drift
