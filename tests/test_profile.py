import json

import drjit as dr
import mitsuba as mi
import numpy as np

from epi_scatter import pipeline
from validation import profile


def test_a_window_holds_its_stage_launches_and_waits():
    """A stage lap closes a window holding the kernels launched and the waiting calls made
    since the last one; the instrumentation is gone afterwards."""
    rec = profile._Recorder()
    eval_before, flag_before = dr.eval, dr.flag(dr.JitFlag.KernelHistory)
    with profile._instrumented(rec):
        clock = pipeline._Clock()
        x = dr.arange(mi.Float, 1000) * 2.0 + 1.0
        clock.lap("first", x)
        y = np.asarray(x * 3.0)             # a numpy transfer: one wait, one kernel
        assert dr.max(mi.Float(y))[0] == 5997.0
        rec.close("second")
    first, second = rec.windows
    assert first["stage"] == "first" and first["launches"].get("JIT", 0) >= 1
    assert first["wait_calls"] >= 2                     # the lap's dr.eval and dr.sync_thread
    assert second["wait_calls"] >= 2 and second["launches"].get("JIT", 0) >= 1
    for w in rec.windows:
        assert 0 <= w["waits"] <= w["wall"] and w["device"] >= 0 and w["codegen"] >= 0
    assert dr.eval is eval_before and pipeline._Clock.lap.__name__ == "lap"
    assert dr.flag(dr.JitFlag.KernelHistory) == flag_before


def test_profile_of_a_tiny_frame_adds_up(tmp_path):
    """The profile of an 8-pixel-wide frame: every stage the render clocks has a window, the
    windows' fields add up to the totals, and the JSON and Markdown are written."""
    out = tmp_path / "profile_8"
    assert profile.main(["shafts_point", "--res", "8", "--repeats", "2", "-o", str(out)]) == 0
    doc = json.loads((tmp_path / "profile_8.json").read_text())
    stages, total = doc["stages"], doc["total"]
    assert {"depth", "rectify", "minmax", "radiance", profile.TAIL} <= set(stages)
    for k in ("wall_ms", "python_ms", "waits_ms", "launches_total", "wait_calls"):
        assert np.isclose(sum(s[k] for s in stages.values()), total[k])
    assert np.isclose(total["python_ms"] + total["waits_ms"], total["wall_ms"])
    assert total["wall_ms"] <= doc["instrumented_wall_ms"]["min"]
    assert total["launches_total"] > 10 and total["device_ms"] > 0
    assert doc["hot_functions"] and all(0 < r["share"] <= 1 for r in doc["hot_functions"])
    text = (tmp_path / "profile_8.md").read_text()
    assert all(f"| {name} |" in text for name in stages)


def test_bad_input_is_an_error_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "p"
    assert profile.main(["no_such_scene", "-o", str(out)]) == 2
    assert "no_such_scene" in capsys.readouterr().err
    assert profile.main(["shafts_point", "--repeats", "0", "-o", str(out)]) == 2
    assert "repeats" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_compare_names_the_images_that_differ(tmp_path, capsys):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    img = np.zeros((2, 2, 3), np.float32)
    np.savez(a, x=img, y=img, z=img)
    np.savez(b, x=img, y=img + np.float32(1e-7), w=img)
    assert profile.differing(str(a), str(b)) == [("w", None), ("y", np.float32(1e-7)),
                                                 ("z", None)]
    assert profile.main(["--compare", str(a), str(b)]) == 1
    assert "3 images differ" in capsys.readouterr().out
    assert profile.main(["--compare", str(a), str(a)]) == 0


def test_ab_summary_reads_the_rounds(tmp_path):
    """``--ab-summary``: per command the median over rounds of the before and after files,
    and after / before."""
    def frame(ms):
        return {"stages_ms": {"total": {"median": ms}}}
    for i, (b, a) in enumerate(((10.0, 6.0), (12.0, 5.0), (30.0, 7.0)), 1):
        for cmd in profile.AB_COMMANDS:
            for name, v in (("before", b), ("after", a)):
                doc = {"frame_over_floor": v} if cmd == "floor512" else frame(v)
                (tmp_path / f"{name}_{cmd}_{i}.json").write_text(json.dumps(doc))
    out = profile.ab_summary(str(tmp_path))
    assert out["f16"]["before"] == {"median": 12.0, "min": 10.0, "rounds": 3}
    assert out["floor512"]["after_over_before"] == 6.0 / 12.0
    assert "| frame 16^2, still | 12.00 | 10.00 | 6.00 | 5.00 | 0.50 |" in \
        (tmp_path / "summary.md").read_text()
