"""Volpath ground truth: chunked seeds, variance of the mean, resume, variants, CLI errors."""
import json
import os

import epi_scatter  # noqa: F401  (LLVM + variant first)
import mitsuba as mi
import numpy as np
import pytest

from epi_scatter.exr import read_exr, read_exr_header
from epi_scatter.scene import load_scene
from validation import ground_truth as gt
from validation.agreement import simple_scene

SCENE_XML = """<scene version="3.0.0">
    <default name="res" value="8"/>
    <medium type="homogeneous" id="fog">
        <float name="sigma_t" value="0.3"/>
        <float name="albedo" value="{albedo}"/>
    </medium>
    <sensor type="perspective">
        <float name="fov" value="50"/>
        <transform name="to_world"><lookat origin="0, 1, -6" target="0, 0.5, 0" up="0, 1, 0"/></transform>
        <ref id="fog" name="medium"/>
        <film type="hdrfilm">
            <integer name="width" value="$res"/><integer name="height" value="$res"/>
            <rfilter type="{rfilter}"/>
        </film>
    </sensor>
    <emitter type="point">
        <point name="position" value="0.4, 2.5, 1"/>
        <rgb name="intensity" value="30, 30, 30"/>
    </emitter>
    <shape type="rectangle">
        <transform name="to_world"><scale value="6"/><rotate x="1" angle="-90"/><translate y="-1"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.5, 0.5, 0.5"/></bsdf>
    </shape>
</scene>
"""


@pytest.fixture
def scene_file(tmp_path):
    path = tmp_path / "tiny.xml"
    path.write_text(SCENE_XML.format(albedo=0.8, rfilter="box"))
    return str(path)


def test_mean_and_variance_of_the_mean(scene_file, tmp_path):
    out = tmp_path / "out"
    meta = gt.render_ground_truth(scene_file, 64, 4, "full", 8, str(out), progress=False)
    mean = read_exr(out / "tiny_full_mean.exr")
    var = read_exr(out / "tiny_full_variance.exr")
    # independent recomputation: chunk k = 16 spp with seed k
    setup = load_scene(scene_file, res=8)
    chunks = np.array([np.array(mi.render(setup.scene, integrator=gt.volpath_integrator(),
                                          spp=16, seed=k), dtype=np.float64) for k in range(4)])
    np.testing.assert_allclose(mean, chunks.mean(0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(var, chunks.var(0, ddof=1) / 4, rtol=1e-4, atol=1e-12)
    assert meta["seeds"] == [0, 1, 2, 3]
    s = meta["settings"]
    assert (s["spp"], s["chunks"], s["spp_per_chunk"], s["variant"]) == (64, 4, 16, "full")
    assert s["integrator"] == {"type": "volpath", "max_depth": 2}
    assert s["mitsuba"] == mi.__version__ and len(s["scene_sha256"]) == 64
    assert meta["noise"]["median_rel_std_error"] > 0
    assert read_exr_header(out / "tiny_full_mean.exr")["spp"] == "64"
    with open(out / "tiny_full.json") as f:
        assert json.load(f) == meta
    assert not os.path.exists(out / "tiny_full.partial")


def test_resume_gives_the_same_result(scene_file, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    gt.render_ground_truth(scene_file, 64, 4, "full", 8, str(a), progress=False)
    assert gt.render_ground_truth(scene_file, 64, 4, "full", 8, str(b), progress=False,
                                  max_chunks=3) is None
    assert os.path.exists(b / "tiny_full.partial")
    assert not os.path.exists(b / "tiny_full_mean.exr")
    meta = gt.render_ground_truth(scene_file, 64, 4, "full", 8, str(b), progress=False)
    assert meta["seeds"] == [0, 1, 2, 3]
    for name in ("tiny_full_mean.exr", "tiny_full_variance.exr"):
        np.testing.assert_array_equal(read_exr(a / name), read_exr(b / name))
    # finished with the same settings: reused, not re-rendered
    again = gt.render_ground_truth(scene_file, 64, 4, "full", 8, str(b), progress=False)
    assert again == meta


def test_resume_with_other_settings_is_an_error(scene_file, tmp_path):
    gt.render_ground_truth(scene_file, 64, 4, "full", 8, str(tmp_path), progress=False,
                           max_chunks=1)
    with pytest.raises(gt.GroundTruthError, match="other settings.*spp"):
        gt.render_ground_truth(scene_file, 128, 4, "full", 8, str(tmp_path), progress=False)
    with open(scene_file, "a") as f:      # a changed scene file changes its hash
        f.write("<!-- edited -->\n")
    with pytest.raises(gt.GroundTruthError, match="scene_sha256"):
        gt.render_ground_truth(scene_file, 64, 4, "full", 8, str(tmp_path), progress=False)


def test_inscatter_variant_blackens_surfaces(tmp_path):
    path = tmp_path / "nofog.xml"
    path.write_text(SCENE_XML.format(albedo=0.0, rfilter="box"))  # no in-scatter at all
    full = gt.render_ground_truth(str(path), 32, 2, "full", 8, str(tmp_path), progress=False)
    ins = gt.render_ground_truth(str(path), 32, 2, "inscatter", 8, str(tmp_path), progress=False)
    assert read_exr(tmp_path / "nofog_full_mean.exr").max() > 0
    assert np.all(read_exr(tmp_path / "nofog_inscatter_mean.exr") == 0)
    assert full["settings"]["variant"] == "full" and ins["settings"]["variant"] == "inscatter"


def test_blacken_surfaces_rejects_textures():
    d = simple_scene(res=4)
    scene = mi.load_dict(d, optimize=False)
    assert gt.blacken_surfaces(scene) == 2
    params = mi.traverse(scene)
    assert all(np.all(np.array(params[k]) == 0) for k in params.keys()
               if k.endswith("reflectance.value"))
    d["box"]["bsdf"]["reflectance"] = {"type": "checkerboard"}
    with pytest.raises(gt.GroundTruthError, match="constant reflectance"):
        gt.blacken_surfaces(mi.load_dict(d, optimize=False))


def test_scene_checks(tmp_path):
    path = tmp_path / "gauss.xml"
    path.write_text(SCENE_XML.format(albedo=0.8, rfilter="gaussian"))
    with pytest.raises(gt.GroundTruthError, match="box"):
        gt.render_ground_truth(str(path), 32, 2, "full", 8, str(tmp_path / "o"), progress=False)
    assert not os.path.exists(tmp_path / "o")
    path.write_text(SCENE_XML.format(albedo=0.8, rfilter="box").replace(
        '<ref id="fog" name="medium"/>', ""))
    with pytest.raises(gt.GroundTruthError, match="no medium"):
        gt.render_ground_truth(str(path), 32, 2, "full", 8, str(tmp_path / "o"), progress=False)


@pytest.mark.parametrize("args,message", [
    (["missing.xml", "--spp", "32", "--chunks", "2"], "not found"),
    (["{scene}", "--spp", "30", "--chunks", "4"], "multiple of chunks"),
    (["{scene}", "--spp", "32", "--chunks", "1"], "chunks must be"),
    (["{scene}", "--spp", "32", "--chunks", "2", "--res", "0"], "res must be"),
])
def test_cli_bad_input(scene_file, tmp_path, capsys, args, message):
    out = tmp_path / "cli"
    argv = [a.format(scene=scene_file) for a in args] + ["--out", str(out), "--quiet"]
    assert gt.main(argv) == 2
    assert message in capsys.readouterr().err
    assert not os.path.exists(out)


def test_cli_argparse_errors(scene_file, tmp_path):
    with pytest.raises(SystemExit) as exc:
        gt.main([scene_file, "--spp", "32", "--chunks", "2", "--variant", "nope",
                 "--out", str(tmp_path)])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        gt.main([scene_file, "--chunks", "2", "--out", str(tmp_path)])   # no --spp


def test_cli_renders(scene_file, tmp_path, capsys):
    assert gt.main([scene_file, "--spp", "32", "--chunks", "2", "--res", "4",
                    "--out", str(tmp_path), "--quiet"]) == 0
    assert "median relative std. error" in capsys.readouterr().out
    assert read_exr(tmp_path / "tiny_full_mean.exr").shape == (4, 4, 3)


def test_build_references_and_agreement_report(tmp_path, capsys):
    """End to end on a tiny scene: references (volpath + oracles + index), then the report."""
    from validation import agreement

    scenes, refs, reports = tmp_path / "scenes", tmp_path / "refs", tmp_path / "reports"
    scenes.mkdir()
    (scenes / "tiny.xml").write_text(SCENE_XML.format(albedo=0.8, rfilter="box"))
    gt.build_references(spp=64, chunks=4, res=8, progress=False, out_root=str(refs),
                        scene_dir=str(scenes))
    with open(refs / "tiny" / "tiny.json") as f:
        index = json.load(f)
    assert set(index["volpath"]) == {"full", "inscatter"}
    assert set(index["oracle"]) == {"px", "aa"}
    assert index["oracle"]["aa"]["settings"]["shadow_epsilon"] > 0
    for kind in ("px", "aa"):
        for term in ("full", "inscatter"):
            assert read_exr(gt.oracle_path(refs / "tiny", "tiny", kind, term)).shape == (8, 8, 3)
    rc = agreement.main(["--references", str(refs), "--scene-dir", str(scenes),
                         "--out", str(reports)])
    assert rc in (0, 1)
    with open(reports / "oracle_agreement.json") as f:
        rep = json.load(f)
    r = rep["scenes"][0]["variants"]["full"]
    assert 0 <= r["ztest_pass_rate"] <= 1 and r["volpath_spp"] == 64
    assert "| tiny | full |" in (reports / "oracle_agreement.md").read_text()
    with pytest.raises(gt.GroundTruthError, match="unknown scene"):
        gt.build_references(stems=["nope"], out_root=str(refs), scene_dir=str(scenes))


def test_crop_and_integrator(scene_file, tmp_path):
    full = gt.render_ground_truth(scene_file, 512, 4, "full", 8, str(tmp_path), progress=False)
    meta = gt.render_ground_truth(scene_file, 512, 4, "full", 8, str(tmp_path), progress=False,
                                  integrator="volpathmis", crop=(2, 4, 4))
    assert meta["settings"]["crop"] == [2, 4, 4] and "crop" not in full["settings"]
    assert meta["settings"]["integrator"]["type"] == "volpathmis"
    win = read_exr(tmp_path / "tiny_full_volpathmis_crop2_4_4_mean.exr")
    assert win.shape == (4, 4, 3)
    ref = read_exr(tmp_path / "tiny_full_mean.exr")[4:8, 2:6]     # rows y0.., columns x0..
    assert abs(win.mean() / ref.mean() - 1) < 0.1
    with pytest.raises(gt.GroundTruthError, match="inside"):
        gt.render_ground_truth(scene_file, 32, 2, "full", 8, str(tmp_path), progress=False,
                               crop=(6, 0, 4))
    with pytest.raises(gt.GroundTruthError, match="integrator"):
        gt.render_ground_truth(scene_file, 32, 2, "full", 8, str(tmp_path), progress=False,
                               integrator="path")


@pytest.mark.parametrize("stem,min_elements", [
    ("fog_box_inside", 2000),
    pytest.param("fog_box_window", 300, marks=pytest.mark.slow),  # slow: the suite's 5 minutes
    pytest.param("sun_room", 300, marks=pytest.mark.slow),
    pytest.param("sun_behind", 700, marks=pytest.mark.slow),
    pytest.param("sun_forest", None, marks=pytest.mark.slow)])
def test_null_fog_boundary_alone_changes_nothing(stem, min_elements):
    """The bounded-fog scenes (the fog bounded by a null cube; fog_box_inside: the light
    inside it, fog_box_window: a spot outside shining in through a window) with sigma_t -> 0
    (scale 1e-9): volpath through the boundary agrees with the exact boundary-free image (the
    oracle, which then has only the surface term) and with volpath of the same scene without
    the boundary shape (a boundary too close to a wall does change volpath's image:
    docs/design.md §4). fog_box_window's lit floor and window reveals are ~120 of the 1024
    pixels (the rest is black in both: zero variance, not tested), hence its smaller
    ``min_elements``; sun_room's lit floor patches likewise. The sun scenes hold a directional
    light; in sun_forest and sun_room the camera is inside the fog, and its sensor then
    references the medium in the scene without the boundary too (at the same 1e-9). A flat
    surface in constant sunlight gives every volpath sample of a pixel the same value but for
    float32 rounding: a relative standard error of ~5e-9 against differences of ~2e-7 from
    the float64 oracle (sun_room, medians), so the variances are floored at float32 rounding
    (``agreement.rounded_variance``, which ``compare`` applies too). sun_forest
    (``min_elements`` None) is compared box against bare only: against the exact image 2 of
    its 77 lit pixels fail at 2048 spp and 3 at 8192 (0.961 of 231 elements), in the boxed and
    the bare render alike: slivers of trunk and leaf edges lit in one and not the other, at
    1e-4 to 1e-3 of the image's 99th percentile (one floor pixel at 2048 spp was chance: with
    262144 spp 0.04194 +- 0.00016 against the oracle's 0.04194)."""
    import xml.etree.ElementTree as ET
    from validation.agreement import compare, light_core_mask, rounded_variance
    from validation.oracle import load_setup, render_oracle

    path = os.path.join(gt.SCENE_DIR, f"{stem}.xml")
    res, spp, chunks = 32, 2048, 32
    setup = load_setup(path, res=res)
    params = mi.traverse(setup.scene)
    params["fog.scale"] = 1e-9
    params.update()
    root = ET.parse(path).getroot()
    root.remove(next(sh for sh in root.findall("shape") if sh.get("id") == "fog_box"))
    bare = mi.load_string(ET.tostring(root, encoding="unicode"), res=str(res), optimize=False)
    bare_params = mi.traverse(bare)
    if "fog.scale" in bare_params:                # the camera inside: the sensor's medium
        bare_params["fog.scale"] = 1e-9
        bare_params.update()

    def volpath(scene):
        ims = np.array([np.array(mi.render(scene, integrator=gt.volpath_integrator(),
                                           spp=spp // chunks, seed=k), dtype=np.float64)
                        for k in range(chunks)])
        return ims.mean(0), ims.var(0, ddof=1) / chunks
    (m_box, v_box), (m_bare, v_bare) = volpath(setup.scene), volpath(bare)
    exact = render_oracle(setup, steps=16, subpixels=4, surface_subpixels=16, refine=4)
    assert float(exact.inscatter.max()) < 1e-5 * float(exact.surface.max())
    core = light_core_mask(setup)
    lit = int(np.count_nonzero((exact.surface > 0).any(-1)))
    for mean, var in ((m_box, v_box), (m_bare, v_bare)) if min_elements else ():
        r = compare(mean, var, exact.full, core)
        print(f"volpath {'with' if mean is m_box else 'without'} the boundary vs exact: "
              f"pass {r['ztest_pass_rate']:.4f} of {r['elements_tested']} elements "
              f"({lit} lit pixels), bias {r['bias_percent']:+.3f} +- "
              f"{r['bias_percent_sigma']:.3f} %")
        assert r["elements_tested"] > min_elements, r
        assert r["ztest_pass_rate"] >= 0.98, r
        assert abs(r["bias_percent"]) < max(0.5, 4 * r["bias_percent_sigma"]), r
    with np.errstate(divide="ignore", invalid="ignore"):
        v = rounded_variance(m_box, v_box) + rounded_variance(m_bare, v_bare)
        z = np.where(v > 0, (m_box - m_bare) / np.sqrt(v), 0.0)
    print(f"with vs without the boundary: |z| > 3 for {np.mean(np.abs(z) > 3):.4f} of the elements")
    assert np.mean(np.abs(z) > 3) < 0.02


def test_blacken_surfaces_keeps_null_fog_boundaries():
    scene = mi.load_file(os.path.join(gt.SCENE_DIR, "fog_box_inside.xml"), res=4,
                         optimize=False)
    n = gt.blacken_surfaces(scene)
    assert n == len(scene.shapes()) - 1 > 0                 # every shape but the fog box


# ------------------------------------------------------------------------------------------------
# The reference oracles' quadrature steps (peak_steps, reference_oracles)
# ------------------------------------------------------------------------------------------------

def _worst_peak_error(g, steps, cuts=41):
    """Largest relative error of the ``steps``-point midpoint rule for ``rho(theta)`` over a
    range of pi rad whose end cuts the HG peak at ``0 .. 4 (1 - |g|)`` from its top (the gamma
    quadrature of ``validation.oracle``: a light seen just off the view ray), against the
    same rule at 16x the points (its own error 1/256 of the figure)."""
    from validation.oracle import hg_phase

    def mid(a, n):
        x = a + (np.arange(n) + 0.5) * (np.pi / n)
        return hg_phase(np.cos(x), abs(g)).sum() * (np.pi / n)

    return max(abs(mid(c, steps) / mid(c, 16 * steps) - 1)
               for c in np.linspace(0.0, 4.0 * (1.0 - abs(g)), cuts))


@pytest.mark.parametrize("g", [0.9, -0.95, 0.99])
def test_peak_midpoints_bound_the_quadrature_error(g):
    """PEAK_MIDPOINTS midpoints per peak width keep the worst relative error of the peak's
    quadrature near 0.075 / k^2 (<= 1.3e-3 at k = 8), whatever g; the old 512 steps at
    g = 0.99 (1.6 midpoints per width) are 2.5 % off."""
    k = gt.PEAK_MIDPOINTS
    n = int(np.ceil(k * np.pi / (1.0 - abs(g))))
    err = _worst_peak_error(g, n)
    assert 0.8 * 0.075 / k ** 2 < err <= 1.3e-3
    assert _worst_peak_error(g, gt.peak_steps(g, 1)) <= err
    if g == 0.99:
        assert _worst_peak_error(g, 512) > 2e-2


def test_peak_steps_rule():
    assert gt.peak_steps(0.0, 512) == 512 and gt.peak_steps(0.99, 4096) == 4096
    assert gt.peak_steps(0.99, 512) == 4096 and gt.peak_steps(-0.99, 1) == 4096
    assert gt.peak_steps(-0.95, 512) == 512 and gt.peak_steps(-0.96, 512) == 1024
    for g in np.linspace(-0.995, 0.995, 41):
        s = gt.peak_steps(g, 1)
        assert s & (s - 1) == 0 and s * (1 - abs(g)) / np.pi >= gt.PEAK_MIDPOINTS
        assert s == 1 or (s // 2) * (1 - abs(g)) / np.pi < gt.PEAK_MIDPOINTS


def test_reference_oracles_follow_the_fog_and_are_committed():
    """Of the bundled scenes only forward_fog (g = 0.99) has its aa steps raised (512 -> 4096);
    every committed reference records the steps the rule gives; the g of a bounded fog is read
    from the interior of its null shape."""
    from validation.oracle import load_setup

    base = dict(gt.REFERENCE_ORACLES)
    for stem in gt.reference_stems():
        setup = load_setup(os.path.join(gt.SCENE_DIR, stem + ".xml"), res=gt.REFERENCE_RES)
        rule = dict(gt.reference_oracles(setup))
        raised = {k for k in rule if rule[k] != base[k]}
        assert raised == ({"aa"} if stem == "forward_fog" else set()), stem
        with open(os.path.join(gt.REFERENCE_ROOT, stem, stem + ".json")) as f:
            saved = json.load(f)["oracle"]
        for kind, kw in rule.items():
            assert {k: saved[kind]["settings"][k] for k in kw} == kw, (stem, kind)
    bounded = load_setup(os.path.join(gt.SCENE_DIR, "sun_forest.xml"), res=16)
    params = mi.traverse(bounded.scene)
    key = next(k for k in params.keys() if k.endswith("phase_function.g"))
    params[key] = 0.99
    params.update()
    assert dict(gt.reference_oracles(bounded))["aa"]["steps"] == 4096
