"""Bad input (issue 6): every unsupported or invalid scene and setting gives a clear error that
names the file, the element and what is supported, exit code 2 from the command line, and no
output file. Scenes are small XML files written next to the output."""
import os

import pytest

from epi_scatter import Settings
from epi_scatter.cli import main
from epi_scatter.scene import SceneError, load_scene

CAMERA = """<sensor type="{camera}"><float name="fov" value="45"/>{camera_medium}
  <transform name="to_world"><lookat origin="0, 0, 5" target="0, 0, 0" up="0, 1, 0"/></transform>
  <film type="hdrfilm"><integer name="width" value="4"/><integer name="height" value="4"/></film>
</sensor>"""
FOG = """<medium type="homogeneous" id="fog"><float name="sigma_t" value="{sigma_t}"/>
  <float name="albedo" value="{albedo}"/><phase type="hg"><float name="g" value="{g}"/></phase>
</medium>"""
POINT = """<emitter type="point"><point name="position" x="1" y="2" z="1"/>
  <rgb name="intensity" value="5"/></emitter>"""
FLOOR = """<shape type="rectangle" id="floor"><transform name="to_world"><scale value="3"/>
  <rotate x="1" angle="-90"/><translate y="-1"/></transform>{extra}</shape>"""


def scene_xml(camera="perspective", medium=None, emitters=POINT, floor_extra="", sigma_t=0.2,
              albedo=0.8, g=0.3):
    medium = FOG.format(sigma_t=sigma_t, albedo=albedo, g=g) if medium is None else medium
    cam_med = '<ref id="fog"/>' if medium else ""
    return ("<scene version='3.0.0'>" + medium + CAMERA.format(camera=camera, camera_medium=cam_med)
            + emitters + FLOOR.format(extra=floor_extra) + "</scene>")


def fails(tmp_path, capsys, text, *messages, extra=(), names_file=True):
    """Render ``text`` (scene XML, or None: no file) from the command line: exit 2, stderr names
    the file (``names_file``; settings name the setting instead) and each of ``messages``,
    nothing written."""
    scene = tmp_path / "scene.xml"
    if text is not None:
        scene.write_text(text)
    out = tmp_path / "out.exr"
    assert main(["render", str(scene), "-o", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert "scene.xml" in err or not names_file, err
    for m in messages:
        assert m in err, err
    assert sorted(os.listdir(tmp_path)) == ([] if text is None else ["scene.xml"])
    return err


def test_missing_scene_file(tmp_path, capsys):
    fails(tmp_path, capsys, None, "scene file not found:", "scene.xml")


def test_malformed_scene_file(tmp_path, capsys):
    fails(tmp_path, capsys, "<scene version='3.0.0'><shape type='sphere'",
          "scene.xml: Mitsuba could not load the scene")


def test_no_emitter(tmp_path, capsys):
    fails(tmp_path, capsys, scene_xml(emitters=""), "scene.xml: no emitter to render",
          "found 0")


def test_area_emitter(tmp_path, capsys):
    """An area light on the floor (Mitsuba lists it among the emitters)."""
    fails(tmp_path, capsys, scene_xml(
        emitters=POINT, floor_extra='<emitter type="area"><rgb name="radiance" value="1"/></emitter>'),
        "is a AreaLight; supported: 'point', 'spot'")


@pytest.mark.parametrize("emitter, kind", [
    ('<emitter type="constant"/>', "ConstantBackgroundEmitter"),
    ('<emitter type="directional"><vector name="direction" x="0" y="-1" z="0"/></emitter>',
     "DirectionalEmitter"),
])
def test_environment_and_other_emitters(tmp_path, capsys, emitter, kind):
    err = fails(tmp_path, capsys, scene_xml(emitters=emitter),
                "supported: 'point', 'spot'", "unsupported_emitters='ignore'")
    assert "Emitter" in err or kind in err


def test_heterogeneous_medium(tmp_path, capsys):
    het = """<medium type="heterogeneous" id="fog"><volume name="sigma_t" type="constvolume">
      <float name="value" value="1"/></volume></medium>"""
    fails(tmp_path, capsys, scene_xml(medium=het),
          "scene.xml: the camera's medium is heterogeneous; only 'homogeneous' media are supported")


def test_missing_medium_renders_surfaces_only_and_says_so(tmp_path, capsys):
    """Not an error: the surfaces alone (exit 0, the file written) and the message says why."""
    scene, out = tmp_path / "scene.xml", tmp_path / "out.exr"
    scene.write_text(scene_xml(medium=""))
    assert main(["render", str(scene), "-o", str(out)]) == 0
    assert "skipped inscatter: the scene has no medium" in capsys.readouterr().out
    assert out.exists()


@pytest.mark.parametrize("value", ["-0.5", "nan", "inf"])
def test_bad_sigma_t(tmp_path, capsys, value):
    fails(tmp_path, capsys, scene_xml(sigma_t=value), "sigma_t must be finite and >= 0")


@pytest.mark.parametrize("value", ["-0.1", "1.5", "nan"])
def test_albedo_outside_unit_interval(tmp_path, capsys, value):
    fails(tmp_path, capsys, scene_xml(albedo=value), "albedo must lie in [0, 1]")


@pytest.mark.parametrize("value", ["1", "-1", "1.5"])
def test_hg_asymmetry_not_below_one(tmp_path, capsys, value):
    """|g| >= 1 (Mitsuba's own hg plugin refuses it first: its message is passed on)."""
    err = fails(tmp_path, capsys, scene_xml(g=value), "scene.xml")
    assert "g" in err and ("|g| < 1" in err or "HG" in err or "hg" in err), err


THINLENS = ('<float name="fov" value="45"/><float name="aperture_radius" value="0.1"/>'
            '<float name="focus_distance" value="5"/>')


@pytest.mark.parametrize("camera, kind", [("orthographic", "OrthographicCamera"),
                                          ("thinlens", "ThinLensCamera")])
def test_unsupported_camera(tmp_path, capsys, camera, kind):
    xml = scene_xml(camera=camera).replace('<float name="fov" value="45"/>', "" if camera ==
                                           "orthographic" else THINLENS)
    fails(tmp_path, capsys, xml, f"scene.xml: sensor is a {kind}; only 'perspective' is supported")


@pytest.mark.parametrize("args, message", [
    (["--slices", "0"], "Settings.slices=0: must be None (auto) or an integer >= 1"),
    (["--gamma-samples", "0"], "Settings.gamma_samples=0: must be a power of two >= 2"),
    (["--gamma-samples", "100"], "Settings.gamma_samples=100: must be a power of two >= 2"),
    (["--rank", "0"], "Settings.rank=0: must be in 1..64"),
    (["--rank", "17", "--kernel-grid", "16x16"], "Settings.rank=17: must be in 1..16 (kernel grid)"),
])
def test_settings_out_of_range(tmp_path, capsys, args, message):
    fails(tmp_path, capsys, scene_xml(), message, extra=args, names_file=False)


def test_settings_out_of_range_api():
    for kw in ({"slices": 0}, {"rank": 65}, {"gamma_samples": 3}, {"kernel_grid": (1, 64)}):
        with pytest.raises(ValueError, match="Settings."):
            Settings(**kw)


def test_none_entry_in_a_scene_dict():
    """mitsuba.load_dict crashes the process (segfault) on a None entry: refused first."""
    with pytest.raises(SceneError, match=r"scene dict\['camera'\]: entry 'medium' is None"):
        load_scene({"type": "scene", "camera": {"type": "perspective", "medium": None}})


def test_nan_light_position(tmp_path, capsys):
    """A NaN in the light's position: Mitsuba loads it; the frame would be NaN everywhere."""
    err = fails(tmp_path, capsys, scene_xml(emitters=POINT.replace('x="1"', 'x="nan"')),
                "scene.xml")
    assert "position must be finite" in err, err


def test_gobo_texture_file_missing(tmp_path, capsys):
    """A textured spot whose bitmap is not there: Mitsuba's own message names the file."""
    spot = ('<emitter type="spot"><texture type="bitmap" name="texture">'
            '<string name="filename" value="missing/gobo.png"/></texture></emitter>')
    fails(tmp_path, capsys, scene_xml(emitters=spot), "Mitsuba could not load the scene",
          '"missing/gobo.png": I/O error')


BOX = """<shape type="cube" id="{id}"><transform name="to_world"><scale value="{s}"/></transform>
  <bsdf type="{bsdf}"/><medium type="homogeneous" name="interior"><float name="sigma_t" value="0.5"/>
  </medium></shape>"""


def test_medium_on_a_non_null_shape(tmp_path, capsys):
    fails(tmp_path, capsys, scene_xml(medium="", emitters=POINT + BOX.format(
        id="glass", s=0.5, bsdf="dielectric")),
        "shape 'glass' has a medium and a SmoothDielectric BSDF; only a 'null' BSDF bounds a fog")


def test_nested_fog_volumes(tmp_path, capsys):
    fails(tmp_path, capsys, scene_xml(medium="", emitters=POINT + BOX.format(
        id="outer", s=2, bsdf="null") + BOX.format(id="inner", s=0.5, bsdf="null")),
        "shapes 'inner', 'outer' carry media; supported: one fog volume")
