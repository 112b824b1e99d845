"""validation.skips: the skip benchmark's rows and the cached camera sequence, at tiny size."""
import epi_scatter  # noqa: F401  (selects LLVM before drjit/mitsuba)

from validation import skips


def test_scene_row_reports_both_renders_and_what_was_skipped():
    row = skips.scene_row("open_fog", 16, 1)
    assert {"rectify", "minmax"} <= set(row["skipped"])
    for name in ("skips", "no_skips"):
        assert row[name]["ms"] > 0 and 0 <= row[name]["relmse"] < 1e-3
    assert row["saving"] == row["no_skips"]["ms"] / row["skips"]["ms"]


def test_sequence_frames_with_the_cache_equal_the_frames_without_skips():
    seq = skips.sequence("shafts_point", 16, 1, shadow_map_size=64)
    assert seq["frames"] == skips.SEQUENCE_FRAMES
    assert seq["max_image_difference_of_max"] == 0.0       # the cache reuses the same map
    assert seq["ms_per_frame"]["cached"] > 0
    text = skips.markdown({"resolution": 16, "repeats": 1, "scenes": [], "sequence": seq,
                           "provenance": {"commit": "x"}})
    assert "FrameCache" in text
