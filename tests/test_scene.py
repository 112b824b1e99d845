"""Scene extraction (epi_scatter/scene.py): what is read, and clear errors for what is not supported."""
import math

import mitsuba as mi
import numpy as np
import pytest

from epi_scatter.scene import SceneError, load_scene

T = mi.ScalarTransform4f


def scene_dict(**over):
    d = {"type": "scene",
         "fog": {"type": "homogeneous", "sigma_t": 0.5, "albedo": {"type": "rgb", "value": [0.9, 0.5, 0.25]},
                 "phase": {"type": "hg", "g": 0.3}},
         "camera": {"type": "perspective", "fov": 40, "medium": {"type": "ref", "id": "fog"},
                    "to_world": T().look_at(origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0]),
                    "film": {"type": "hdrfilm", "width": 8, "height": 6}},
         "light": {"type": "point", "position": [1, 2, 3], "intensity": {"type": "rgb", "value": [4, 5, 6]}}}
    d.update(over)
    return {k: v for k, v in d.items() if v is not None}


def test_extracts_camera_light_medium():
    s = load_scene(scene_dict())
    np.testing.assert_allclose(s.camera.origin, [0, 0, 5], atol=1e-6)
    assert (s.camera.width, s.camera.height, s.camera.fov_x) == (8, 6, pytest.approx(40))
    assert s.light.kind == "point"
    np.testing.assert_allclose(s.light.position, [1, 2, 3], atol=1e-6)
    np.testing.assert_allclose(s.light.intensity, [4, 5, 6], atol=1e-5)
    np.testing.assert_allclose(s.medium.sigma_t, 0.5, atol=1e-6)
    np.testing.assert_allclose(s.medium.sigma_s, [0.45, 0.25, 0.125], atol=1e-6)
    assert s.medium.g == pytest.approx(0.3) and s.medium.grey
    assert s.camera_light_distance == pytest.approx(math.sqrt(1 + 4 + 4))


def test_spot_cone_in_radians():
    s = load_scene(scene_dict(light={"type": "spot", "cutoff_angle": 30, "beam_width": 20,
                                     "to_world": T().look_at(origin=[0, 3, 0], target=[0, 0, 0], up=[0, 0, 1])}))
    assert s.light.kind == "spot"
    assert s.light.cutoff == pytest.approx(math.radians(30)) and s.light.beam_width == pytest.approx(math.radians(20))
    np.testing.assert_allclose(s.light.axis, [0, -1, 0], atol=1e-6)
    assert s.light.falloff(math.cos(math.radians(25))) == pytest.approx(0.5, abs=1e-6)


def test_no_medium_is_surfaces_only():
    d = scene_dict()
    del d["fog"], d["camera"]["medium"]
    assert load_scene(d).medium is None


@pytest.mark.parametrize("over, message", [
    ({"light": None}, r"no emitter to render \(found 0\); supported: 'point', 'spot'.*"
                      "'directional'"),
    ({"light": {"type": "constant"}}, "emitter 'light' is a ConstantBackgroundEmitter; "
                                      "supported: 'point', 'spot'"),
    ({"light": {"type": "directional", "direction": [0, -1, 0]}},
     "'light' is a directional light .* the fog fills the whole scene .* Bound the fog"),
    ({"camera": {"type": "orthographic"}}, "only 'perspective' is supported"),
])
def test_unsupported_content_is_named(over, message):
    with pytest.raises(SceneError, match=message):
        load_scene(scene_dict(**over))


def test_unsupported_emitters_ignored_on_request():
    """``unsupported_emitters="ignore"``: the supported lights, the others named; with none
    supported left, still an error."""
    s = load_scene(scene_dict(sky={"type": "constant"}), unsupported_emitters="ignore")
    assert [lt.id for lt in s.lights] == ["light"]
    assert s.ignored == ("'sky' (ConstantBackgroundEmitter)",)
    with pytest.raises(SceneError, match=r"no emitter to render \(found 1: Constant"):
        load_scene(scene_dict(light={"type": "constant"}), unsupported_emitters="ignore")
    with pytest.raises(ValueError, match="unsupported_emitters='maybe': supported: error, ignore"):
        load_scene(scene_dict(), unsupported_emitters="maybe")


def test_any_sensor_of_the_scene():
    """``sensor``: an index or a sensor object (default the first); another than the first is
    the only sensor of ``SceneSetup.scene`` (a copy); out of range: named."""
    side = {**scene_dict()["camera"], "film": {"type": "hdrfilm", "width": 4, "height": 3},
            "to_world": T().look_at(origin=[5, 0, 0], target=[0, 0, 0], up=[0, 1, 0])}
    scene = mi.load_dict(scene_dict(side=side), optimize=False)
    assert load_scene(scene).camera.width == 8 and load_scene(scene).scene is scene
    for s in (load_scene(scene, sensor=1), load_scene(scene, sensor=scene.sensors()[1])):
        np.testing.assert_allclose(s.camera.origin, [5, 0, 0], atol=1e-6)
        assert s.camera.width == 4 and [x.id() for x in s.scene.sensors()] == ["side"]
        np.testing.assert_allclose(s.medium.sigma_t, 0.5)
    with pytest.raises(SceneError, match="sensor 2 asked for, the scene has 2 sensors"):
        load_scene(scene, sensor=2)


def test_fog_bounded_by_a_null_shape():
    """A medium inside a null-boundary cube: the setup's medium is that interior, ``volume``
    holds the shape, and ``scene`` (every trace) lacks the boundary; a medium on a diffuse
    shell is refused by name."""
    box = {"type": "cube", "bsdf": {"type": "null"},
           "interior": {"type": "homogeneous", "sigma_t": 0.5}}
    d = scene_dict(box=box)
    del d["fog"], d["camera"]["medium"]
    s = load_scene(d)
    assert s.volume is not None and s.volume.kind == "cube" and not s.volume.camera_inside
    np.testing.assert_allclose(s.medium.sigma_t, 0.5)
    assert [sh.id() for sh in s.scene.shapes()] == []
    box["bsdf"] = {"type": "diffuse"}
    with pytest.raises(SceneError, match="shape 'box' has a medium and a SmoothDiffuse BSDF"):
        load_scene(d)


def test_heterogeneous_medium_refused():
    grid = mi.VolumeGrid(np.ones((2, 2, 2, 1), np.float32))
    d = scene_dict(fog={"type": "heterogeneous", "sigma_t": {"type": "gridvolume", "grid": grid}})
    with pytest.raises(SceneError, match="heterogeneous"):
        load_scene(d)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(SceneError, match="scene file not found: .*nope.xml"):
        load_scene(tmp_path / "nope.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<scene version='3.0.0'><shape type='sphere'")
    with pytest.raises(SceneError, match="bad.xml: Mitsuba could not load the scene"):
        load_scene(bad)


@pytest.mark.parametrize("fog, message", [
    ({"type": "homogeneous", "sigma_t": -1.0}, "sigma_t must be finite and >= 0"),
    ({"type": "homogeneous", "sigma_t": float("nan")}, "sigma_t must be finite and >= 0"),
    ({"type": "homogeneous", "sigma_t": 1.0, "albedo": 1.5}, r"albedo must lie in \[0, 1\]"),
    ({"type": "homogeneous", "sigma_t": 1.0, "phase": {"type": "hg", "g": 1.0}}, "hg"),
    ({"type": "homogeneous", "sigma_t": 1.0, "phase": {"type": "rayleigh"}}, "Rayleigh.* not supported"),
])
def test_invalid_medium_parameters(fog, message):
    with pytest.raises(SceneError, match=message):
        load_scene(scene_dict(fog=fog))


@pytest.mark.parametrize("d", [1, 3, 79, 1414, 2827, 5654])
def test_divide_matches_integer_division(d):
    """scene.divide (float32 with an integer correction, opaque divisor) against numpy's
    divmod over every index near the multiples of d and random ones below 2^21; at and above
    2^21 the integer division itself."""
    from conftest import to_np
    from epi_scatter.scene import divide, opaque
    rng = np.random.default_rng(d)
    end = 1 << 21
    near = (np.arange(0, end, d)[:, None] + np.array([-1, 0, 1])).ravel()
    idx = np.unique(np.concatenate([near[(near >= 0) & (near < end)],
                                    rng.integers(0, end, 20000)])).astype(np.uint32)
    q, r = divide(mi.UInt32(idx), d, end - 1)
    assert np.array_equal(to_np(q), idx // d) and np.array_equal(to_np(r), idx % d)
    big = np.array([end, end + 7, 3 * end + 5], np.uint32)
    q, r = divide(mi.UInt32(big), d, int(big.max()) + 1)
    assert np.array_equal(to_np(q), big // d) and np.array_equal(to_np(r), big % d)
    assert float(to_np(opaque(0.25))[0]) == 0.25


# ------------------------------------------------------------------------------------------
# Cameras and films as Mitsuba has them, against the oracle (Mitsuba's own sensor rays)
# ------------------------------------------------------------------------------------------
def _lit_sphere(film, **camera):
    """A point light on screen above a sphere (a shadow shaft to the floor), fog; the camera's
    film and perspective properties from the arguments."""
    from conftest import camera_dict, floor_dict, point_light, sphere_dict
    cam = camera_dict((0.3, 1.4, 5), (0, 0.8, 0), fov=50, sigma_t=0.15)
    cam["film"].update(film)
    cam.update(camera)
    return {"type": "scene", "camera": cam, "light": point_light((0.4, 2.6, -0.5), 12.0),
            "floor": floor_dict(), "ball": sphere_dict((0.2, 1.3, -0.3), 0.45)}


WIDE = {"width": 40, "height": 24}
CROP = {"crop_offset_x": 22, "crop_offset_y": 3, "crop_width": 15, "crop_height": 19}


@pytest.mark.parametrize("film, camera", [
    (WIDE, {}), ({"width": 20, "height": 36}, {}),
    *[(WIDE, {"fov_axis": a}) for a in ("x", "y", "diagonal", "smaller", "larger")],
    ({**WIDE, **CROP}, {}), ({**WIDE, **CROP}, {"principal_point_offset_x": 0.2,
                                               "principal_point_offset_y": -0.1}),
], ids=["wide", "tall", "fov_x", "fov_y", "fov_diagonal", "fov_smaller", "fov_larger", "crop",
        "crop_offset_centre"])
def test_films_and_fov_axes_match_the_oracle(film, camera):
    """Non-square films, every ``fov_axis``, a ``crop_*`` window (alone and with a principal
    point offset): the image has Mitsuba's size (``mi.render``'s) and is within the usual
    thresholds of the oracle, which traces Mitsuba's own sensor rays. A crop window is the
    oracle of the whole film cut to the window (the oracle renders whole films)."""
    from epi_scatter import render
    from validation import metrics, oracle
    d = _lit_sphere(film, **camera)
    ours = render(d).image
    whole = _lit_sphere({k: v for k, v in film.items() if not k.startswith("crop")}, **camera)
    ref = oracle.render_oracle(oracle.load_setup(whole)).full
    if "crop_width" in film:
        x, y = film["crop_offset_x"], film["crop_offset_y"]
        ref = ref[y:y + film["crop_height"], x:x + film["crop_width"]]
    volpath = mi.render(mi.load_dict({**d, "integrator": {"type": "volpath", "max_depth": 2}}),
                        spp=1)
    assert ours.shape == volpath.shape == ref.shape
    assert metrics.relmse(ref, ours) <= 2e-4 and metrics.flip(ref, ours) <= 0.02


def test_fov_axis_sets_the_window():
    """``Camera.window`` is the tangent of half the fov along the axis ``fov_axis`` names."""
    t = math.tan(math.radians(25))
    for axis, (wx, wy) in {"x": (t, t * 24 / 40), "y": (t * 40 / 24, t),
                           "smaller": (t * 40 / 24, t), "larger": (t, t * 24 / 40)}.items():
        x0, x1, y0, y1 = load_scene(_lit_sphere(WIDE, fov_axis=axis)).camera.window
        np.testing.assert_allclose([abs(x1 - x0) / 2, abs(y1 - y0) / 2], [wx, wy], rtol=1e-5)


@pytest.mark.parametrize("sensor, message", [
    ({"type": "thinlens", "aperture_radius": 0.05, "focus_distance": 5},
     "sensor is a ThinLensCamera; only 'perspective' is supported: a 'thinlens' \\(depth of "
     "field\\) .* one centre of projection; .* Use 'perspective' with the same fov, to_world "
     "and film"),
    ({"type": "orthographic"}, "sensor is a OrthographicCamera; only 'perspective' is "
                               "supported: an 'orthographic' camera's rays are parallel"),
    ({"type": "radiancemeter"}, "sensor is a RadianceMeter; only 'perspective' is supported"),
])
def test_other_sensors_are_refused_with_the_reason(sensor, message):
    d = _lit_sphere(WIDE)
    d["camera"] = {**{k: d["camera"][k] for k in ("to_world", "film", "medium")}, **sensor}
    if sensor["type"] == "radiancemeter":
        d["camera"] = {"type": "radiancemeter", "origin": [0, 1, 5], "direction": [0, 0, -1],
                       "film": {"type": "hdrfilm", "width": 1, "height": 1}}
    with pytest.raises(SceneError, match=message):
        load_scene(d)


def _fixed_film(tmp_path, name, width, height, film_extra=""):
    """projector_slide (a relative texture path) with a film of its own size, no $res."""
    from conftest import SCENE_DIR
    if not (tmp_path / "textures").exists():
        (tmp_path / "textures").symlink_to(SCENE_DIR / "textures")
    text = (SCENE_DIR / "projector_slide.xml").read_text()
    text = text.replace('<integer name="width" value="$res"/>',
                        f'<integer name="width" value="{width}"/>{film_extra}')
    path = tmp_path / name
    path.write_text(text.replace('<integer name="height" value="$res"/>',
                                 f'<integer name="height" value="{height}"/>'))
    return path


def test_res_resizes_a_film_without_res(tmp_path):
    """``res`` on a file whose film does not use ``$res``: the film becomes ``res`` wide, the
    height in proportion; the same image as the file written at that size (textures found
    next to the file)."""
    from epi_scatter import render
    s = load_scene(_fixed_film(tmp_path, "fixed.xml", 60, 40), res=30)
    assert (s.camera.width, s.camera.height) == (30, 20)
    want = render(load_scene(_fixed_film(tmp_path, "small.xml", 30, 20))).image
    np.testing.assert_array_equal(render(s).image, want)
    crop = _fixed_film(tmp_path, "crop.xml", 60, 40, '<integer name="crop_width" value="9"/>')
    with pytest.raises(SceneError, match="crop.xml: res=30: the film has a crop window and "
                                         "does not use \\$res; set its size in the file"):
        load_scene(crop, res=30)
    with pytest.raises(SceneError, match=r"Found unused parameters:\s+- \$spp_typo=4"):
        load_scene(_fixed_film(tmp_path, "fixed.xml", 60, 40), res=30, spp_typo=4)
