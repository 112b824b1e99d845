"""The Mitsuba integrator plugin ``epipolar``: ``mi.render`` returns ``render``'s image bitwise
(every bundled scene, several sensors, ``load_dict``, Mitsuba's default mesh merging), its
properties are the Settings, the scene's integrator is honoured or explained."""
import re
from dataclasses import replace

import mitsuba as mi
import numpy as np
import pytest

import epi_scatter
from conftest import SCENE_DIR, SCENE_STEMS, camera_dict, floor_dict, point_light, sphere_dict
from epi_scatter import SceneError, Settings
from epi_scatter.cli import main
from epi_scatter.exr import read_exr
from epi_scatter.integrator import EpipolarIntegrator, difference, properties

OURS = Settings(slices=300, kernel_grid=(32, 48), rank=3, rectification="resample",
                shadow_map_size=256, sample_tolerance=0.2, resolve_edges=False)
INTEGRATOR = re.compile(r"<integrator .*?</integrator>", re.S)


def scene_file(tmp_path, stem, integrator):
    """The bundled scene ``stem`` with its integrator element replaced, written next to a link
    to the bundled textures (relative paths resolve)."""
    (tmp_path / "textures").symlink_to(SCENE_DIR / "textures")
    path = tmp_path / f"{stem}.xml"
    path.write_text(INTEGRATOR.sub(integrator, (SCENE_DIR / f"{stem}.xml").read_text(), 1))
    return path


def xml(settings):
    """``<integrator type="epipolar">`` with ``settings``' properties."""
    tag = {int: "integer", float: "float", bool: "boolean", str: "string"}
    body = "".join(
        f'<{tag[type(v)]} name="{k}" value="{str(v).lower() if type(v) is bool else v}"/>'
        for k, v in properties(settings).items() if k != "type")
    return f'<integrator type="epipolar">{body}</integrator>'


def two_lamps(**integrator):
    return {"type": "scene", "integrator": {"type": "epipolar", **integrator},
            "camera": camera_dict((0, 1.5, 5), (0, 0.5, 0), width=20, height=16),
            "light": point_light((0.5, 2.5, 0), 8.0), "floor": floor_dict(),
            "ball": sphere_dict((0, 0.6, 0), 0.5)}


@pytest.mark.parametrize("stem", SCENE_STEMS)
def test_every_scene_renders_bitwise_through_mi_render(stem, tmp_path):
    """The XML line, Mitsuba's defaults (mesh merging on): ``render``'s image, bitwise."""
    scene = mi.load_file(str(scene_file(tmp_path, stem, '<integrator type="epipolar"/>')),
                         res="32")
    image = mi.render(scene)
    assert isinstance(image, mi.TensorXf) and image.shape == (32, 32, 3)
    want = epi_scatter.render(epi_scatter.load_scene(SCENE_DIR / f"{stem}.xml", res=32)).image
    np.testing.assert_array_equal(np.asarray(image), want)


def test_properties_are_the_settings(tmp_path):
    """XML and dict spellings round-trip; to_string lists the settings in force; a scene's
    integrator properties are ``render``'s settings when it is given none."""
    path = scene_file(tmp_path, "shafts_point", xml(OURS))
    scene = mi.load_file(str(path), res="32")
    assert scene.integrator().settings == OURS
    assert mi.load_dict(properties(OURS)).settings == OURS
    assert mi.load_dict({"type": "epipolar"}).settings == Settings()
    text = scene.integrator().to_string()
    assert "kernel_grid = '32x48'" in text and "rank = 3" in text and "slices = 300" in text
    result = epi_scatter.render(path)
    assert result.settings == epi_scatter.render(path, OURS).settings
    np.testing.assert_array_equal(np.asarray(mi.render(scene)),
                                  epi_scatter.render(scene, OURS).image)


@pytest.mark.parametrize("props, message", [
    ({"rnak": 3}, "unknown property 'rnak'"),
    ({"rank": "3"}, "property 'rank' = '3' has type str, expected int"),
    ({"skips": 1}, "property 'skips' = 1 has type int, expected bool"),
    ({"rank": 99}, re.escape("Settings.rank=99: must be in 1..64")),
    ({"slices": -2}, re.escape("Settings.slices=-2")),
    ({"kernel_grid": "big"}, "kernel_grid 'big': expected e.g. 64x64"),
    ({"rectification": "magic"}, "Settings.rectification='magic': supported: trace, resample"),
    ({"aovs": "d:normals"}, "aovs 'd:normals': expected \"name:type,...\" with type one of "
                            "inscatter, surface, depth, intervals, slice"),
    ({"aovs": "depth"}, "aovs 'depth': expected"),
])
def test_bad_properties_fail_clearly(props, message):
    with pytest.raises(Exception, match=message):
        mi.load_dict({"type": "epipolar", **props})


def test_spp_is_subpixels_and_warnings_reach_the_log(capfd):
    """spp = n^2: n x n subpixel rays; another spp: the square below it, said in the log; the
    Result's warnings (an ignored envmap) go to Mitsuba's log."""
    scene = mi.load_dict({**two_lamps(unsupported_emitters="ignore"),
                          "sky": {"type": "constant", "radiance": 0.1}})
    aa = epi_scatter.render(scene, Settings(subpixels=2, unsupported_emitters="ignore")).image
    np.testing.assert_array_equal(np.asarray(mi.render(scene, spp=4)), aa)
    capfd.readouterr()
    np.testing.assert_array_equal(np.asarray(mi.render(scene, spp=5)), aa)
    log = capfd.readouterr().out       # Mitsuba's log writes to stdout
    assert "spp=5 is not a square; rendering 2 x 2 = 4 rays per pixel" in log
    assert "WARN" in log and "ignored emitters: 'sky'" in log


def test_aovs_are_the_results_tensors(capfd):
    """Channels after the colour, named in the film's bitmap; per-ray stages averaged over a
    pixel's subpixel rays, one channel per light; none (said in the log) without a pass."""
    path = SCENE_DIR / "two_lights.xml"
    scene = mi.load_file(str(path), res="16")
    plugin = mi.load_dict({"type": "epipolar", "aovs": "i:inscatter, s:surface,d:depth,"
                                                       "n:intervals,k:slice"})
    assert "aovs = 'i:inscatter,s:surface,d:depth,n:intervals,k:slice'" in str(plugin)
    image = np.asarray(mi.render(scene, integrator=plugin, spp=4))
    film = scene.sensors()[0].film().bitmap().struct_()
    assert [film[i].name for i in range(len(film))] == [
        "R", "G", "B", "i.R", "i.G", "i.B", "s.R", "s.G", "s.B", "d.T", "n.lamp", "n.spot",
        "k.lamp", "k.spot"]
    r = epi_scatter.render(epi_scatter.load_scene(path, res=16), Settings(subpixels=2))
    stages = [r.stages[k].mean(axis=2).astype(np.float32) for k in
              ("depth", "lamp/intervals", "spot/intervals", "lamp/slice", "spot/slice")]
    np.testing.assert_array_equal(image, np.dstack([r.image, r.inscatter, r.surface, *stages]))
    dark = mi.load_dict({**two_lamps(aovs="n:intervals,d:depth"), "camera": camera_dict(
        (0, 1.5, 5), (0, 0.5, 0), width=20, height=16, medium=False)})
    capfd.readouterr()
    assert mi.render(dark).shape == (16, 20, 4)          # colour and depth
    assert "no channel for aovs n: no light pass ran (the scene has no medium)" in \
        capfd.readouterr().out


def test_write_bitmap_reads_back_equal(tmp_path):
    scene = mi.load_dict(two_lamps())
    image = mi.render(scene)
    mi.util.write_bitmap(str(tmp_path / "o.exr"), image, write_async=False)
    mi.util.write_bitmap(str(tmp_path / "o.png"), image, write_async=False)
    np.testing.assert_array_equal(np.asarray(mi.Bitmap(str(tmp_path / "o.exr"))),
                                  np.asarray(image))
    assert np.asarray(mi.Bitmap(str(tmp_path / "o.png"))).shape == (16, 20, 3)


@pytest.mark.parametrize("crop", [{}, {"crop_offset_x": 3, "crop_offset_y": 5,
                                         "crop_width": 11, "crop_height": 7}])
def test_aovs_through_any_film(crop):
    """With AOVs, the film develops the values: a gaussian filter changes nothing, an rgba
    film adds alpha 1, a crop window renders the window (``render`` of the same film)."""
    d = two_lamps(aovs="d:depth")
    d["camera"]["film"].update(pixel_format="rgba", rfilter={"type": "gaussian"}, **crop)
    image = np.asarray(mi.render(mi.load_dict(d)))
    r = epi_scatter.render({**d, "integrator": {"type": "epipolar"}})
    assert image.shape == (crop.get("crop_height", 16), crop.get("crop_width", 20), 5)
    np.testing.assert_array_equal(image[..., :3], r.image)
    assert np.all(image[..., 3] == 1)
    np.testing.assert_array_equal(image[..., 4], r.stages["depth"])


def test_several_sensors():
    """``mi.render`` in a loop over the sensors (index or object): each sensor's image is
    that of the scene holding that sensor alone."""
    views = [camera_dict((0, 1.5, 5), (0, 0.5, 0), width=20, height=16),
             camera_dict((4, 2, 2), (0, 0.5, 0), width=12, height=18)]
    scene = mi.load_dict({**two_lamps(), "camera": views[0], "side": views[1]})
    for i, sensor in enumerate(scene.sensors()):
        alone = epi_scatter.render({**two_lamps(), "camera": views[i]}).image
        np.testing.assert_array_equal(np.asarray(mi.render(scene, sensor=i)), alone)
        np.testing.assert_array_equal(np.asarray(mi.render(scene, sensor=sensor)), alone)
        np.testing.assert_array_equal(epi_scatter.render(scene, sensor=i).image, alone)


def test_load_dict_scene_with_the_integrator():
    d = two_lamps(rank=2, slices=64)
    scene = mi.load_dict(d)
    assert isinstance(scene.integrator(), EpipolarIntegrator)
    want = epi_scatter.render(d, Settings(rank=2, slices=64)).image
    np.testing.assert_array_equal(np.asarray(mi.render(scene)), want)
    np.testing.assert_array_equal(epi_scatter.render(d).image, want)


def test_render_takes_the_scene_integrators_settings():
    """``render(scene)`` without settings: the integrator's, ``unsupported_emitters`` too."""
    d = {**two_lamps(unsupported_emitters="ignore", rank=2), "sky": {"type": "constant"}}
    result = epi_scatter.render(d)
    assert result.settings["rank"] == 2 and "ignored emitters" in result.warnings
    with pytest.raises(SceneError, match="'sky' is a ConstantBackgroundEmitter"):
        epi_scatter.render(d, Settings())


@pytest.mark.parametrize("integrator, found", [
    ({"type": "volpath", "max_depth": 8}, "volpath with max_depth 8: it also renders multiple"),
    ({"type": "volpath", "max_depth": -1}, "volpath with max_depth -1: it also renders"),
    ({"type": "volpathmis", "max_depth": 1}, "volpathmis with max_depth 1: it renders no "
                                             "scattered light"),
    ({"type": "path", "max_depth": 3}, "path with max_depth 3: it ignores participating media"),
    ({"type": "direct"}, "direct: it ignores participating media"),
])
def test_another_integrator_is_explained(integrator, found):
    d = {**two_lamps(), "integrator": integrator}
    result = epi_scatter.render(d)
    assert found in result.warnings["integrator"]
    assert "as volpath with max_depth 2" in result.warnings["integrator"]
    np.testing.assert_array_equal(result.image, epi_scatter.render(two_lamps()).image)


def test_same_integrators_are_not_explained():
    for integrator in ({"type": "volpath", "max_depth": 2}, {"type": "volpathmis", "max_depth": 2},
                       {"type": "epipolar"}, None):
        assert difference(None if integrator is None else mi.load_dict(integrator)) is None


def test_cli_takes_the_integrators_properties_and_flags_override(tmp_path):
    path = scene_file(tmp_path, "shafts_point", xml(OURS))
    out = tmp_path / "o.exr"
    assert main(["render", str(path), "--res", "24", "-o", str(out)]) == 0
    want = epi_scatter.render(epi_scatter.load_scene(path, res=24), OURS).image
    np.testing.assert_array_equal(read_exr(out), want)
    assert main(["render", str(path), "--res", "24", "-o", str(out), "--rank", "2"]) == 0
    want = epi_scatter.render(epi_scatter.load_scene(path, res=24), replace(OURS, rank=2)).image
    np.testing.assert_array_equal(read_exr(out), want)


def test_cli_names_another_integrator(tmp_path, capsys):
    path = scene_file(tmp_path, "shafts_point", '<integrator type="volpath">'
                      '<integer name="max_depth" value="8"/></integrator>')
    assert main(["render", str(path), "--res", "16", "-o", str(tmp_path / "o.exr")]) == 0
    assert ("warning, integrator: the scene's integrator is volpath with max_depth 8: it also "
            "renders multiple scattering") in capsys.readouterr().err


def test_scene_from_outside_switches_by_its_integrator_line():
    """Mitsuba's Cornell box (mitsuba_scenes/external/cbox_fog.xml, a fog and a spot light
    added): the file's volpath line renders what the algorithm does (no warning), the
    epipolar line renders through ``mi.render`` bitwise as ``render``, within the usual
    thresholds of the oracle (``check.py``; at 64^2 here, 256^2 in reports/)."""
    import importlib.util
    path = SCENE_DIR / "external" / "check.py"
    spec = importlib.util.spec_from_file_location("external_check", path)
    check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check)
    row = check.check(res=64)
    assert row["integrator_in_file"] == "VolumetricPathIntegrator"
    assert row["integrator_warning"] is None and row["mi_render_equals_render"]
    assert row["pass"], row
