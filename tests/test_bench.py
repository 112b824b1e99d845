"""validation.bench: Pareto fronts and equal-error ratios against brute force and known power
laws; a tiny end-to-end sweep (child processes, outputs); bad input."""
import json
import math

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
