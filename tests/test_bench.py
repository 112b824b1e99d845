"""validation.bench: Pareto fronts and equal-error ratios against brute force and known power
laws; a tiny end-to-end sweep (child processes, outputs); bad input."""
import json
import math
import pathlib

import numpy as np
import pytest

from validation import bench


def brute_front(points):
    """Points no other point beats in both coordinates (strictly in one), sorted by time."""
    keep = [i for i, (t, e) in enumerate(points)
            if not any((t2 <= t and e2 <= e and (t2 < t or e2 < e)) for t2, e2 in points)]
    # equal duplicates: keep the first only
    seen, out = set(), []
    for i in sorted(keep, key=lambda i: points[i]):
        if points[i] not in seen:
            seen.add(points[i])
            out.append(i)
    return out


def test_pareto_front_vs_brute_force(rng):
    for _ in range(200):
        n = int(rng.integers(1, 12))
        pts = [(float(rng.choice([1, 2, 3, 5, 8])), float(rng.choice([1e-4, 1e-3, 1e-2, 0.1])))
               for _ in range(n)]
        got = bench.pareto_front(pts)
        assert [pts[i] for i in got] == [pts[i] for i in brute_front(pts)]


def test_time_at_error_recovers_a_power_law():
    """t = c e^-k is a line in log-log: interpolation between measured points is exact."""
    c, k = 3.0, 0.5
    front = [(c * e ** -k, e) for e in (1e-1, 1e-2, 1e-3, 1e-5)]
    for level in (1e-1, 3e-2, 1e-3, 2e-4, 1e-5):
        assert bench.time_at_error(front, level) == pytest.approx(c * level ** -k, rel=1e-12)
    assert bench.time_at_error(front, 0.2) is None          # above the front: no extrapolation
    assert bench.time_at_error(front, 1e-6) is None         # below it
    assert bench.time_at_error([(5.0, 1e-3)], 1e-3) == 5.0
    assert bench.time_at_error([(5.0, 1e-3)], 1e-4) is None


def test_ratio_at_interpolated_and_out_of_range():
    ours = [(10.0, 1e-2), (20.0, 1e-4), (15.0, 5e-2)]       # (15, 5e-2) is dominated
    peer = [(100.0 * 10 ** i, 10.0 ** -(i + 2)) for i in range(4)]   # t = 1 / e
    r = bench.ratio_at(ours, peer, 1e-3)
    t_ours = math.exp(math.log(10) + 0.5 * math.log(2))      # halfway in log error
    assert r["status"] == "interpolated"
    assert r["ratio"] == pytest.approx(1000.0 / t_ours)
    # ours below 1e-1 everywhere: a bound from ours' cheapest point, never an extrapolation
    r = bench.ratio_at(ours, [(1.0, 1.0), (3.0, 1e-2)], 1e-1)
    assert r["ratio"] is None and r["status"] == "out of range"
    assert r["bound"]["ratio_at_least"] == pytest.approx(
        math.exp(0.5 * math.log(3.0)) / 10.0)               # peer at 1e-1 (interpolated) / 10
    # the peer never reaches 1e-5... and neither do we: no bound
    r = bench.ratio_at(ours, peer, 1e-6)
    assert r["status"] == "out of range" and r["bound"] is None
    # the peer never reaches 1e-4: at least its most accurate point's time over ours
    r = bench.ratio_at(ours, [(50.0, 1e-2), (60.0, 1e-3)], 1e-4)
    assert r["bound"]["ratio_at_least"] == pytest.approx(60.0 / 20.0)
    # we never reach the level, the peer does: an upper bound
    r = bench.ratio_at([(10.0, 1e-2)], peer, 1e-4)
    assert r["bound"]["ratio_at_most"] == pytest.approx(1e4 / 10.0)


def test_growth_exponent():
    x = np.array([1.0, 4.0, 16.0])
    assert bench.growth_exponent(x, 3 * x ** 1.2) == pytest.approx(1.2)


def test_every_full_mode_point_is_a_valid_setting():
    from epi_scatter import Settings
    for mode in bench.MODES.values():
        for method, params in mode["points"]:
            assert method in bench.METHODS
            if method.startswith("epipolar"):
                Settings(**params)
            assert bench.knob(method, params)
    methods = {m for m, _ in bench.MODES["full"]["points"]}
    assert methods == set(bench.METHODS)
    assert {"shafts_point", "facing_light"} <= set(bench.MODES["full"]["scenes"])
    assert len(bench.MODES["full"]["scenes"]) >= 4


def test_full_mode_has_points_of_ours_coarser_than_the_default():
    """Points no finer than Settings() in any knob that sets the cost (so the front can reach
    above 1e-3): one strictly coarser in slice spacing, gamma samples, rank and sample spacing
    at once, edges blended."""
    from epi_scatter import Settings
    d = Settings()
    ours = [Settings(**p) for m, p in bench.MODES["full"]["points"] if m == bench.OURS]

    def no_finer(s):
        return (s.slice_spacing >= d.slice_spacing and s.gamma_samples <= d.gamma_samples
                and s.rank <= d.rank and s.sample_spacing >= d.sample_spacing
                and s.resolve_edges <= d.resolve_edges)
    coarse = [s for s in ours if no_finer(s) and s != d]
    assert any(s.slice_spacing > d.slice_spacing and s.gamma_samples < d.gamma_samples
               and s.rank < d.rank and s.sample_spacing > d.sample_spacing
               and not s.resolve_edges for s in coarse)
    assert min(s.gamma_samples for s in coarse) <= d.gamma_samples // 32
    assert max(s.slice_spacing for s in coarse) >= 8 * d.slice_spacing


def test_tiny_sweep_end_to_end(tmp_path):
    """One scene at 16x16, one point of four methods, a two-resolution scaling: every output
    is written, every row has times, errors and memory, the ratios have both levels."""
    cfg = {"scenes": ["shafts_point"], "res": 16, "repeats": 1,
           "points": bench._points([{"slice_spacing": 4.0, "gamma_samples": 64}],
                                   [{"gamma_samples": 64}], [(16, 128)], [], [1], []),
           "scaling": {"scene": "shafts_point", "res": [16, 24], "repeats": 1,
                       "slice_res": 16, "slice_spacing": []}}
    doc = bench.sweep(output=str(tmp_path), config=cfg, progress=False)
    assert {p.name for p in tmp_path.iterdir()} == {"bench.json", "bench.md", "shafts_point.png"}
    assert json.loads((tmp_path / "bench.json").read_text())["rows"] == doc["rows"]
    assert len(doc["rows"]) == 4
    for r in doc["rows"]:
        assert r["repeats"] == 1 and r["time_ms"]["full"] > 0 and r["peak_rss_mb"] > 0
        for term in bench.TERMS:
            assert np.isfinite(r["errors"][term]["relmse"]) and r["errors"][term]["flip"] >= 0
    vp = next(r for r in doc["rows"] if r["method"] == "volpath")
    ours = next(r for r in doc["rows"] if r["method"] == "epipolar")
    assert "antialiased" not in ours["reference"] and vp["reference"] != ours["reference"]
    assert vp["errors"]["inscatter"]["relmse"] > ours["errors"]["inscatter"]["relmse"]
    peers = doc["ratios"]["shafts_point"]["inscatter"]
    assert set(peers) == {"epipolar scan", "raymarch equiangular", "volpath"}
    assert all(set(v) == {"0.0001", "0.001"} for v in peers.values())
    assert [r["sweep"] for r in doc["scaling"]] == ["resolution", "resolution"]
    assert "depth" in doc["scaling_summary"]["resolution"]
    md = (tmp_path / "bench.md").read_text()
    assert "Peer time / our time" in md and "Scaling" in md
    (tmp_path / "bench.md").unlink()                       # the report again from the JSON
    assert bench.main(["report", str(tmp_path / "bench.json")]) == 0
    assert (tmp_path / "bench.md").read_text() == md


def test_bad_input_fails_before_writing(tmp_path, capsys):
    cfg = dict(bench.MODES["quick"], scenes=["no_such_scene"])
    with pytest.raises(FileNotFoundError, match="no_such_scene"):
        bench.sweep(output=str(tmp_path / "out"), config=cfg, progress=False)
    cfg = dict(bench.MODES["quick"], points=[("rasteriser", {})])
    with pytest.raises(ValueError, match="supported: epipolar"):
        bench.sweep(output=str(tmp_path / "out"), config=cfg, progress=False)
    assert not (tmp_path / "out").exists()
    with pytest.raises(SystemExit):
        bench.main(["sweep", "--mode", "fast"])
    assert "invalid choice" in capsys.readouterr().err
    for command in ("frame", "plugin"):
        assert bench.main([command, "--scene", "no_such_scene"]) == 2
        assert "no_such_scene" in capsys.readouterr().err


def test_cli_forwards_to_bench(capsys):
    from validation import cli
    assert cli.main(["bench", "frame", "--scene", "no_such_scene"]) == 2
    assert "bench frame: error" in capsys.readouterr().err



def test_floor_is_a_lower_bound_of_the_frame(tmp_path):
    """``bench floor``: the frame and its floor (depth + one unshadowed table lookup per ray)
    are both timed, and the frame, which does all the floor does and more, is not cheaper."""
    out = tmp_path / "floor.json"
    assert bench.main(["floor", "--scene", "shafts_point", "--res", "64", "--repeats", "3",
                       "-o", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["resolution"] == 64 and doc["ms"]["floor"] > 0
    assert doc["frame_over_floor"] >= 1.0, doc


def test_phase_times_the_scene_and_its_isotropic_twin(tmp_path):
    """``bench phase``: forward_fog's HG frame and the same scene with g = 0, both timed in
    the same run; the ratio is theirs."""
    out = tmp_path / "phase.json"
    assert bench.main(["phase", "--scenes", "forward_fog", "--res", "32", "--repeats", "1",
                       "-o", str(out)]) == 0
    (doc,) = json.loads(out.read_text())
    assert doc["g"] == pytest.approx(0.99) and set(doc["total_ms"]) == {"g = 0.99", "g = 0"}
    assert min(doc["total_ms"].values()) > 0
    assert doc["ratio"] == pytest.approx(doc["total_ms"]["g = 0.99"] / doc["total_ms"]["g = 0"])


def test_sun_times_the_scene_and_shafts_point(tmp_path):
    """``bench sun``: sun_forest's frame and shafts_point's, in the same run."""
    out = tmp_path / "sun.json"
    assert bench.main(["sun", "--res", "32", "--repeats", "1", "-o", str(out)]) == 0
    (doc,) = json.loads(out.read_text())
    assert set(doc["total_ms"]) == {"sun_forest", "shafts_point"} and min(doc["total_ms"].values()) > 0
    assert doc["ratio"] == pytest.approx(doc["total_ms"]["sun_forest"] / doc["total_ms"]["shafts_point"])


def test_in_turns_loads_a_function_variant_anew_each_round(scene_path):
    """A variant given as a loader is called once per round (the compiling one too) and
    in_turns keeps none of the scenes it loaded: they are referenced as often as a control
    loaded after it."""
    import sys
    from epi_scatter import Settings, load_scene
    loaded = []

    def load():
        loaded.append(load_scene(scene_path("open_fog"), res=8))
        return loaded[-1]
    other = load_scene(scene_path("shafts_point"), res=8)
    ms = bench.in_turns({"fn": load, "other": other}, Settings(), 2)
    assert len(loaded) == 3 and set(ms) == {"fn", "other"} and min(ms.values()) > 0
    load()                                      # a control that in_turns never saw
    assert len({sys.getrefcount(x) for x in loaded}) == 1


def test_a_mode_sets_its_own_targets():
    """``target_lines`` judges the peers of the mode's ``targets`` (the sun mode: the uniform
    marcher, the sun's only one) and defaults to ``TARGETS``; a bound below the target does
    not decide it."""
    met = {"ratio": 2.0, "status": "interpolated"}
    low = {"ratio": None, "status": "out of range",
           "bound": {"ratio_at_least": 0.5, "why": "ours is below the level"}}
    terms = {"inscatter": {"raymarch uniform": {"0.0001": met, "0.001": low},
                           "raymarch equiangular": {"0.0001": met, "0.001": met}}}
    doc = {"ratios": {"sun_room": terms}, "config": bench.MODES["sun"]}
    lines = bench.target_lines(doc)
    assert len(lines) == 2 and all("raymarch uniform" in ln for ln in lines)
    assert lines[0].endswith("| met |") and "undecided" in lines[1]
    default = bench.target_lines({"ratios": {"sun_room": terms}, "config": {}})
    assert [ln.split(" | ")[1] for ln in default] == ["raymarch equiangular"] * 2


def test_level_targets_judge_each_level_on_every_scene():
    """``level_target_lines``: issue 21's least ratio per level (1.5x at 1e-3, 3x at 1e-4) on
    every scene, thin shafts or not; a bound in the wrong direction leaves it undecided; a
    mode's ``level_targets`` replaces the default."""
    two = {"ratio": 2.0, "status": "interpolated"}
    low = {"ratio": None, "status": "out of range",
           "bound": {"ratio_at_least": 0.9, "why": "ours is below the level"}}
    doc = {"ratios": {"colonnade": {"inscatter": {"raymarch equiangular": {
        "0.0001": two, "0.001": two}}}, "facing_light": {"inscatter": {
            "raymarch equiangular": {"0.0001": low, "0.001": two}}}}, "config": {}}
    lines = bench.level_target_lines(doc)
    assert [ln.split(" | ")[2:4] + [ln.split(" | ")[-1]] for ln in lines] == [
        ["0.0001", ">= 3x", "missed (ours 1.5x too slow) |"], ["0.001", ">= 1.5x", "met |"],
        ["0.0001", ">= 3x", "undecided (out of range) |"], ["0.001", ">= 1.5x", "met |"]]
    doc["config"] = {"level_targets": {"raymarch equiangular": {"0.001": 2.5}}}
    assert [ln.split(" | ")[-1] for ln in bench.level_target_lines(doc)] == [
        "missed (ours 1.2x too slow) |"] * 2


def _sweep_doc(measured):
    """A sweep document of OURS's rows: {params json: {scene: (ms, in-scatter relMSE)}}."""
    rows = [{"scene": s, "method": bench.OURS, "params": json.loads(p), "time_ms": {"full": t},
             "errors": {"inscatter": {"relmse": e, "flip": 0.01}}}
            for p, per in measured.items() for s, (t, e) in per.items()]
    return {"config": {"scenes": ["s1", "s2"], "res": 16}, "rows": rows, "command": "sweep",
            "provenance": {"commit": "abc", "cores": 2}}


SWEEP = _sweep_doc({
    '{"gamma_samples": 32}': {"s1": (10, 5e-4), "s2": (10, 2e-3)},        # misses 1e-3 on s2
    '{"slice_spacing": 2.0, "gamma_samples": 64}': {"s1": (1, 5e-4), "s2": (20, 5e-4)},
    '{"gamma_samples": 128}': {"s1": (14, 5e-5), "s2": (14, 5e-5)},
    '{"gamma_samples": 8}': {"s1": (1, 1e-9)}})                            # s2 not measured


def test_presets_cheapest_reaching_every_scene():
    """Cheapest by the sum (21 ms) or by the slowest scene (14 ms); a setting measured on one
    scene only is no candidate; a level that none reaches names the closest setting; times
    measured again replace the sweep's, errors measured again count with them."""
    levels = {"a": 1e-3, "b": 1e-4, "c": 1e-6}
    cands = bench.preset_candidates(SWEEP)
    assert [c["params"] for c in cands] == [{"gamma_samples": 32}, {"gamma_samples": 64},
                                            {"gamma_samples": 128}]     # defaults left out
    by_sum, by_max = (bench.select_presets(cands, levels, by) for by in ("sum", "max"))
    assert by_sum["a"]["params"] == {"gamma_samples": 64}
    assert by_sum["a"]["by_other"] == {"gamma_samples": 128} == by_max["a"]["params"]
    assert by_max["a"]["by_other"] == {"gamma_samples": 64}
    assert (by_sum["a"]["sum_ms"], by_sum["a"]["max_ms"], by_sum["a"]["reaching"],
            by_sum["a"]["candidates"]) == (21, 20, 2, 3)
    assert by_sum["b"]["params"] == by_max["b"]["params"] == {"gamma_samples": 128}
    assert by_sum["c"]["params"] is None and by_sum["c"]["closest"]["worst"] == 5e-5
    cands[1]["again"] = {"s1": {"relmse": 5e-4, "ms": 15}, "s2": {"relmse": 5e-4, "ms": 15}}
    cands[2]["again"] = {"s1": {"relmse": 2e-3, "ms": 1}, "s2": {"relmse": 5e-5, "ms": 1}}
    again = bench.select_presets(cands, levels, "sum")
    assert again["a"]["params"] == {"gamma_samples": 64} and again["a"]["sum_ms"] == 30
    assert again["b"]["params"] is None and again["b"]["closest"]["worst"] == 5e-4
    with pytest.raises(ValueError, match="supported: sum, max"):
        bench.select_presets(cands, levels, "mean")
    blended = _sweep_doc({'{"resolve_edges": false}': {"s1": (1, 1e-9), "s2": (1, 1e-9)},
                          '{"resolve_edges": true}': {"s1": (2, 1e-9), "s2": (2, 1e-9)}})
    assert [c["params"] for c in bench.preset_pool(blended, 1e-3)] == [{}]   # PRESET_EXCLUDED


def test_presets_command_writes_both_or_nothing(tmp_path, capsys, monkeypatch):
    """The command on a sweep (the renders in turns replaced by the sweep's own figures):
    JSON and Markdown with every preset; bad input: exit 2, nothing written."""
    from epi_scatter.pipeline import PRESET_LEVELS

    def again(cands, scenes, res, repeats):
        for c in cands:
            c["again"] = c["sweep"]
    monkeypatch.setattr(bench, "time_candidates", again)
    (tmp_path / "sweep.json").write_text(json.dumps(SWEEP))
    out = tmp_path / "p"
    assert bench.main(["presets", str(tmp_path / "sweep.json"), "-o", str(out)]) == 0
    doc = json.loads((tmp_path / "p.json").read_text())
    assert list(doc["presets"]) == list(PRESET_LEVELS)
    assert doc["presets"]["draft"]["params"] == {"gamma_samples": 64}
    md = (tmp_path / "p.md").read_text()
    assert all(f"| {name} |" in md for name in doc["presets"])
    (tmp_path / "bad.json").write_text(json.dumps({"rows": []}))
    for bad, message in (("bad.json", "not a bench sweep"), ("none.json", "none.json")):
        assert bench.main(["presets", str(tmp_path / bad), "-o", str(tmp_path / "q")]) == 2
        assert message in capsys.readouterr().err
    assert bench.main(["presets", str(tmp_path / "sweep.json"), "--repeats", "0", "-o",
                       str(tmp_path / "q")]) == 2
    assert "--repeats 0" in capsys.readouterr().err
    assert not (tmp_path / "q.json").exists() and not (tmp_path / "q.md").exists()


def test_committed_presets_are_the_package_s():
    """reports/presets.json is what ``presets`` selects: its candidates are the committed
    sweep's settings that reach the loosest level on every scene, with the sweep's figures,
    and its choice follows from them and its figures in turns; epi_scatter.PRESETS holds the
    same settings (editing one without the other fails here); every preset, rendered again,
    was within its level on every scene."""
    from epi_scatter.pipeline import PRESET_LEVELS, PRESETS
    root = pathlib.Path(bench.ROOT)
    doc = json.loads((root / "reports" / "presets.json").read_text())
    sweep = json.loads((root / doc["sweep"]["path"]).read_text())
    assert doc["levels"] == PRESET_LEVELS
    loosest = max(PRESET_LEVELS.values())
    assert doc["excluded"] == bench.PRESET_EXCLUDED
    assert [{k: c[k] for k in ("params", "knob", "sweep")} for c in doc["candidates"]] == \
        bench.preset_pool(sweep, loosest)
    assert bench.select_presets(doc["candidates"], PRESET_LEVELS, doc["by"]) == doc["presets"]
    assert {k: v["params"] for k, v in doc["presets"].items()} == PRESETS
    for name, p in doc["presets"].items():
        c = next(c for c in doc["candidates"] if c["params"] == p["params"])
        assert set(c["again"]) == set(sweep["config"]["scenes"])
        assert all(v["relmse"] <= PRESET_LEVELS[name] for v in c["again"].values()), name


@pytest.mark.slow   # the three presets on the four bench scenes at 256x256: about 20 s
def test_presets_reach_their_level_on_every_bench_scene():
    from epi_scatter.pipeline import PRESET_LEVELS, PRESETS
    cands = [{"params": v} for v in PRESETS.values()]
    bench.time_candidates(cands, bench.MODES["presets"]["scenes"],
                          bench.MODES["presets"]["res"], repeats=1)
    for name, c in zip(PRESETS, cands):
        for s, v in c["again"].items():
            assert v["relmse"] <= PRESET_LEVELS[name], (name, s, v)
