"""The scene set of ``mitsuba_scenes/``: every XML loads, follows the rules the pipeline and the
ground truth rely on, and its metadata JSON agrees with what Mitsuba actually loads.

Scenes are read with Mitsuba directly (``mi.load_file(..., optimize=False)``), not through the
renderer's scene extraction: a scene may hold several emitters, textured spots and projectors."""
import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import epi_scatter  # noqa: F401  (selects LLVM and the variant before mitsuba/drjit)
from epi_scatter.volume import MAX_SHINING_IN
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

SCENE_DIR = Path(__file__).resolve().parent.parent / "mitsuba_scenes"
SCENE_FILES = sorted(SCENE_DIR.glob("*.xml"))
STEMS = [p.stem for p in SCENE_FILES]

REQUIRED = ["shafts_point", "spot_window", "facing_light", "light_behind", "dense",
            "thin_haze", "chromatic_back", "colonnade", "open_fog", "two_lights", "gobo_spot",
            "projector_slide", "fog_box_inside", "fog_box_window", "sun_forest", "sun_room",
            "sun_behind"]
META_KEYS = {"name", "description", "stresses", "light", "lights", "camera_light_distance",
             "sigma_t", "albedo", "phase", "sigma_t_D", "epipole", "fog_boundary", "reference",
             "thresholds"}
LIGHT_KEYS = {"id", "type", "position", "camera_light_distance", "sigma_t_D", "epipole",
              "texture"}
SUN_KEYS = LIGHT_KEYS | {"direction", "anti_epipole"}
BUILTIN_SHAPES = {"rectangle", "cube", "sphere", "disk", "cylinder"}
EMITTER_CLASS = {"point": "PointLight", "spot": "SpotLight", "projector": "Projector",
                 "directional": "DirectionalEmitter"}
#: the texture child of each emitter kind that may (spot) or must (projector) have one, and the
#: texture plugins allowed there
TEXTURE_SLOT = {"spot": ("texture", {"checkerboard", "bitmap"}),
                "projector": ("irradiance", {"bitmap"})}


class Loaded:
    """One scene: its XML tree, its metadata, and the Mitsuba scene (unmerged shapes)."""

    def __init__(self, path: Path):
        self.path = path
        self.tree = ET.parse(path).getroot()
        meta_path = path.with_suffix(".json")
        self.meta = json.loads(meta_path.read_text()) if meta_path.exists() else None
        # optimize=False keeps one Mitsuba shape per XML shape (the default merges meshes).
        self.scene = mi.load_file(str(path), optimize=False)
        self.params = mi.traverse(self.scene)
        self.sensor = self.scene.sensors()[0]
        # the fog: the sensor's medium, or the interior of the null shape that bounds it
        self.boundaries = [sh for sh in self.scene.shapes()
                           if sh.bsdf().class_name() == "Null"]
        self.medium = (self.sensor.get_medium() if not self.boundaries
                       else self.boundaries[0].interior_medium())

    def light_positions(self) -> list[np.ndarray | None]:
        """Every emitter's position: point ``position``, spot/projector ``to_world`` origin;
        None for a directional light (the sun)."""
        out = []
        for em in self.scene.emitters():
            p = mi.traverse(em)
            if em.class_name() == "DirectionalEmitter":
                out.append(None)
            elif "position" in p:                         # point light
                out.append(np.array(p["position"], dtype=np.float64).ravel())
            else:
                m = np.array(p["to_world"].matrix, dtype=np.float64).reshape(-1, 4, 4)[0]
                out.append(m[:3, 3].copy())
        return out

    def camera_position(self) -> np.ndarray:
        return np.array(self.sensor.world_transform().translation(), dtype=np.float64).ravel()

    def medium_rgb(self, name: str) -> np.ndarray:
        p = mi.traverse(self.medium)
        v = np.array(p[f"{name}.value.value"], dtype=np.float64).ravel()
        v = np.broadcast_to(v, (3,)) if v.size == 1 else v
        return v * (p["scale"] if name == "sigma_t" else 1.0)


@pytest.fixture(scope="module")
def scenes():
    return {p.stem: Loaded(p) for p in SCENE_FILES}


def test_scene_set_complete():
    assert len(SCENE_FILES) >= 9
    missing = set(REQUIRED) - set(STEMS)
    assert not missing, f"missing scenes: {sorted(missing)}"


# --------------------------------------------------------------------------------------------
# The XML itself (rules the loaded scene cannot show)
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("stem", STEMS)
def test_xml_rules(scenes, stem):
    root = scenes[stem].tree
    assert root.tag == "scene" and root.get("version") == "3.0.0"
    defaults = {d.get("name"): d.get("value") for d in root.findall("default")}
    assert defaults.get("res") == "256"

    (integ,) = root.findall("integrator")
    assert integ.get("type") == "volpath"
    assert {i.get("name"): i.get("value") for i in integ.findall("integer")} == {"max_depth": "2"}

    (medium,) = root.findall("medium")
    assert medium.get("type") == "homogeneous" and medium.get("id") == "fog"
    assert medium.findall("phase") == [] or medium.find("phase").get("type") in ("isotropic", "hg")

    # the fog fills all space (the sensor references it) or is bounded by one null cube
    # ``fog_box`` with the medium as its interior (the sensor references it only when the
    # camera is inside: ``camera_inside`` in the JSON, checked in test_metadata)
    bounds = [sh for sh in root.findall("shape") if sh.find("bsdf").get("type") == "null"]
    assert len(bounds) <= 1
    (sensor,) = root.findall("sensor")
    assert sensor.get("type") == "perspective"
    inside = bool(bounds) and scenes[stem].meta["fog_boundary"]["camera_inside"]
    assert ([r.get("id") for r in sensor.findall("ref") if r.get("name") == "medium"]
            == ([] if bounds and not inside else ["fog"]))
    for sh in bounds:
        assert sh.get("type") == "cube" and sh.get("id") == "fog_box"
        assert [(r.get("name"), r.get("id")) for r in sh.findall("ref")] == [("interior", "fog")]
    film = sensor.find("film")
    assert film.get("type") == "hdrfilm"
    ints = {i.get("name"): i.get("value") for i in film.findall("integer")}
    assert ints["width"] == "$res" and ints["height"] == "$res"
    assert film.find("rfilter").get("type") == "box"
    assert {s.get("name"): s.get("value") for s in film.findall("string")}["pixel_format"] == "rgb"

    emitters = root.findall("emitter")
    assert emitters
    ids = [e.get("id") for e in emitters]
    assert all(ids) and len(set(ids)) == len(ids), f"emitter ids must be unique: {ids}"
    for em in emitters:
        kind = em.get("type")
        assert kind in EMITTER_CLASS, f"emitter '{em.get('id')}' is a {kind}"
        textures = em.findall("texture")
        if kind == "directional":              # the sun: a direction and an irradiance
            assert textures == [] and bounds, "a sun needs a bounded fog"
            assert [v.get("name") for v in em.findall("vector")] == ["direction"]
            assert [v.get("name") for v in em.findall("rgb")] == ["irradiance"]
            continue
        if kind == "point":
            assert textures == []
            continue
        slot, allowed = TEXTURE_SLOT[kind]
        assert len(textures) <= 1 and [t.get("name") for t in textures] in ([], [slot])
        if kind == "projector":
            assert len(textures) == 1, "a projector carries its slide (a bitmap irradiance)"
        for tex in textures:
            assert tex.get("type") in allowed
            if tex.get("type") == "bitmap":
                (fn,) = [x.get("value") for x in tex.findall("string")
                         if x.get("name") == "filename"]
                assert (SCENE_DIR / fn).is_file(), f"missing texture file {fn}"

    for shape in root.findall("shape"):
        if shape in bounds:
            continue
        assert shape.get("type") in BUILTIN_SHAPES
        assert shape.findall("ref") == [], "shapes must not carry interior/exterior media"
        assert shape.findall("medium") == []
        (bsdf,) = shape.findall("bsdf")
        assert bsdf.get("type") == "diffuse"
        (refl,) = list(bsdf)
        assert refl.tag == "rgb" and refl.get("name") == "reflectance"
        assert all(0.0 <= float(x) <= 1.0 for x in refl.get("value").split(","))


# --------------------------------------------------------------------------------------------
# The loaded scene
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("stem", STEMS)
def test_loaded_scene(scenes, stem):
    sc = scenes[stem]
    emitters = sc.scene.emitters()
    assert [e.id() for e in emitters] == [e.get("id") for e in sc.tree.findall("emitter")]
    assert all(e.class_name() in EMITTER_CLASS.values() for e in emitters)
    assert sc.sensor.class_name() == "PerspectiveCamera"
    assert sc.medium is not None and sc.medium.is_homogeneous() and sc.medium.id() == "fog"
    film = sc.sensor.film()
    assert list(film.size()) == [256, 256]
    assert film.rfilter().class_name() == "BoxFilter"
    assert sc.scene.integrator().class_name() == "VolumetricPathIntegrator"
    # The in-scatter-only variant zeroes every 'reflectance.value': one per shape (the null
    # fog boundary has none).
    refl = [k for k in sc.params.keys() if k.endswith("reflectance.value")]
    assert len(refl) == len(sc.scene.shapes()) - len(sc.boundaries)
    albedo = sc.medium_rgb("albedo")
    assert np.all((albedo >= 0) & (albedo <= 1))
    assert np.all(sc.medium_rgb("sigma_t") > 0)


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _back_face_fraction(scene: mi.Scene, origin: np.ndarray, n: int = 512) -> float:
    """Fraction of rays from ``origin`` whose first hit is a back face (1 inside a closed shape)."""
    d = _fibonacci_sphere(n)
    o = np.broadcast_to(origin, d.shape)
    ray = mi.Ray3f(mi.Point3f(*[mi.Float(np.ascontiguousarray(o[:, k], dtype=np.float32))
                                for k in range(3)]),
                   mi.Vector3f(*[mi.Float(np.ascontiguousarray(d[:, k], dtype=np.float32))
                                 for k in range(3)]))
    si = scene.ray_intersect(ray)
    back = si.is_valid() & (dr.dot(si.n, ray.d) > 0)
    return float(np.count_nonzero(np.array(back))) / n


@pytest.mark.parametrize("stem", STEMS)
def test_light_and_camera_outside_occluders(scenes, stem):
    sc = scenes[stem]
    occluders = sc.scene
    if sc.boundaries:           # the lights and the camera may be inside the fog box: the rest
        occluders = mi.load_dict({"type": "scene", **{
            f"s{k}": sh for k, sh in enumerate(sc.scene.shapes()) if sh not in sc.boundaries}})
    for pos in sc.light_positions():
        if pos is not None:                 # the sun is nowhere
            assert _back_face_fraction(occluders, pos) < 0.5
    assert _back_face_fraction(occluders, sc.camera_position()) < 0.5   # it too may be in the fog


# --------------------------------------------------------------------------------------------
# Metadata JSON
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("stem", STEMS)
def test_metadata(scenes, stem):
    sc = scenes[stem]
    meta = sc.meta
    assert meta is not None, f"{stem}.json is missing"
    assert META_KEYS <= set(meta), f"missing keys {META_KEYS - set(meta)}"
    assert meta["name"] == stem
    assert isinstance(meta["description"], str) and meta["description"]
    assert isinstance(meta["stresses"], list) and meta["stresses"]

    emitters = sc.scene.emitters()
    kinds = [meta["light"]] if isinstance(meta["light"], str) else meta["light"]
    assert isinstance(meta["light"], str) == (len(emitters) == 1)
    assert [EMITTER_CLASS[k] for k in kinds] == [e.class_name() for e in emitters]
    assert len(meta["lights"]) == len(emitters)

    C = sc.camera_position()
    np.testing.assert_allclose(meta["sigma_t"], sc.medium_rgb("sigma_t"), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(meta["albedo"], sc.medium_rgb("albedo"), rtol=1e-5, atol=1e-7)

    mp = mi.traverse(sc.medium)
    if meta["phase"]["type"] == "hg":
        assert abs(float(mp["phase_function.g"][0]) - meta["phase"]["g"]) < 1e-6
    else:
        assert meta["phase"] == {"type": "isotropic"}
        assert "phase_function.g" not in mp

    for lm, em, L, kind in zip(meta["lights"], emitters, sc.light_positions(), kinds):
        keys = SUN_KEYS if kind == "directional" else LIGHT_KEYS
        assert keys <= set(lm), f"missing keys {keys - set(lm)}"
        assert lm["id"] == em.id() and lm["type"] == kind
        if kind == "directional":
            _check_sun(sc, lm, em)
            continue
        np.testing.assert_allclose(lm["position"], L, atol=1e-5)
        D = float(np.linalg.norm(L - C))
        assert abs(lm["camera_light_distance"] - D) < 1e-3
        np.testing.assert_allclose(lm["sigma_t_D"], np.array(meta["sigma_t"]) * D, rtol=1e-3)
        assert lm["epipole"] == _epipole(sc, L)
        _check_texture(lm, em)
    # the top-level fields describe the first light
    first = meta["lights"][0]
    assert meta["camera_light_distance"] == first["camera_light_distance"]
    assert meta["sigma_t_D"] == first["sigma_t_D"] and meta["epipole"] == first["epipole"]

    fb = meta["fog_boundary"]
    assert (fb is None) == (not sc.boundaries)
    if fb is not None:
        (sh,) = sc.boundaries
        bb = sh.bbox()
        np.testing.assert_allclose([list(bb.min), list(bb.max)], [fb["lo"], fb["hi"]], atol=1e-5)
        C = sc.camera_position()
        inside = bool(np.all((C > np.array(fb["lo"])) & (C < np.array(fb["hi"]))))
        assert fb["camera_inside"] is inside
        assert (sc.sensor.get_medium() is not None) == inside
        # boundaries clear of every surface: no other shape's bbox within 0.5 of a face
        for other in sc.scene.shapes():
            if other is sh:
                continue
            ob = other.bbox()
            lo, hi = np.array(list(ob.min)), np.array(list(ob.max))
            for axis in range(3):
                for face in (fb["lo"][axis], fb["hi"][axis]):
                    crosses = lo[axis] - 0.5 < face < hi[axis] + 0.5
                    overlaps = all(lo[k] < fb["hi"][k] and hi[k] > fb["lo"][k]
                                   for k in range(3) if k != axis)
                    assert not (crosses and overlaps), (other.id(), axis, face)
        # the box's silhouette on screen (camera outside): every corner in front of the
        # camera, inside the frame
        corners = np.array([[(fb["lo"], fb["hi"])[k >> i & 1][i] for i in range(3)]
                            for k in range(8)], np.float64)
        for P in corners if not inside else []:
            z, x, y = _image_coords(sc, P)
            assert z > 0 and abs(x) < 1 and abs(y) < 1, (P, x, y)
        # a light outside the box shines in: only through a grey fog (the renderer refuses a
        # chromatic one), from close enough that sigma_t times its distance to the far side of
        # the box stays far from float32's limit (epi_scatter.volume.MAX_SHINING_IN = 60)
        for lm in meta["lights"]:
            if lm["type"] == "directional":          # the sun shines in from outside too
                assert len(set(meta["sigma_t"])) == 1, "a sun needs a grey fog"
                continue
            L = np.array(lm["position"])
            if np.all((np.array(fb["lo"]) < L) & (L < np.array(fb["hi"]))):
                continue
            assert len(set(meta["sigma_t"])) == 1, "a light outside needs a grey fog"
            far = float(np.linalg.norm(corners - L, axis=1).max())
            assert meta["sigma_t"][0] * far < 0.5 * MAX_SHINING_IN, (lm["id"], far)

    ref = meta["reference"]
    assert ref["resolution"] == [256, 256]
    assert ref["spp"] is None or (isinstance(ref["spp"], int) and ref["spp"] > 0)
    th = meta["thresholds"]
    assert {"relmse", "flip_mean", "reason"} <= set(th)
    assert th["relmse"] > 0 and th["flip_mean"] > 0


def _image_coords(sc, P):
    """``(z, x, y)`` of the point ``P`` for the loaded camera: depth along the view axis and
    the image coordinates in [-1, 1] across the frame (fov along x, square film)."""
    C = sc.camera_position()
    M = np.array(sc.sensor.world_transform().matrix, dtype=np.float64).reshape(4, 4)
    right, up, fwd = M[:3, 0], M[:3, 1], M[:3, 2]
    d = np.asarray(P, np.float64) - C
    z = d @ fwd / np.linalg.norm(fwd)
    t = math.tan(math.radians(float(mi.traverse(sc.sensor)["x_fov"][0])) / 2)
    return z, d @ right / np.linalg.norm(right) / z / t, d @ up / np.linalg.norm(up) / z / t


def _epipole(sc, L, towards=None) -> str:
    """Epipole class of a light at ``L`` from the loaded camera (fov along x, square film), or
    of the point at infinity in the direction ``towards``."""
    z, x, y = _image_coords(sc, L if towards is None else sc.camera_position() + towards)
    if z <= 0:
        return "behind_camera"
    return "on_screen" if abs(x) < 1 and abs(y) < 1 else "off_screen"


def _check_sun(sc, lm, em):
    """A directional light's JSON entry: no position or distance, its ``direction`` the way
    Mitsuba's light travels (``-ds.d`` of ``sample_direction``), the epipole (towards the sun)
    and the anti-epipole (where its light goes) as the loaded camera sees them."""
    assert lm["position"] is None and lm["camera_light_distance"] is None
    assert lm["sigma_t_D"] is None and lm["texture"] is None
    ds, _ = em.sample_direction(dr.zeros(mi.Interaction3f, 1), mi.Point2f(0.5, 0.5), True)
    d = -np.array(ds.d, dtype=np.float64).reshape(3)
    np.testing.assert_allclose(lm["direction"], d, atol=1e-5)
    assert lm["epipole"] == _epipole(sc, None, -d)
    assert lm["anti_epipole"] == _epipole(sc, None, d)


def _check_texture(lm, em):
    """The JSON's texture entry is what the loaded emitter holds (a spot without texture has
    the constant 1; a bitmap's resolution is its file's)."""
    p = mi.traverse(em)
    slot = {"SpotLight": "texture", "Projector": "irradiance"}.get(em.class_name())
    tex = lm["texture"]
    if slot is None:
        assert tex is None
        return
    if tex is None:
        assert em.class_name() == "SpotLight"
        assert np.all(np.array(p["texture.value"]) == 1.0), "untextured spot: constant 1"
        return
    if tex["type"] == "checkerboard":
        assert f"{slot}.color0.value" in p and f"{slot}.color1.value" in p
        np.testing.assert_allclose(np.array(p[f"{slot}.color0.value"]).ravel(),
                                   np.broadcast_to(tex["color0"], 3), atol=1e-6)
        np.testing.assert_allclose(np.array(p[f"{slot}.color1.value"]).ravel(),
                                   np.broadcast_to(tex["color1"], 3), atol=1e-6)
    else:
        assert tex["type"] == "bitmap"
        path = SCENE_DIR / tex["file"]
        assert path.is_file(), f"missing texture file {path}"
        data = np.array(p[f"{slot}.data"])
        bmp = mi.Bitmap(str(path))
        assert data.shape[:2] == (bmp.height(), bmp.width())


def test_required_scene_properties(scenes):
    """The properties each required scene exists for."""
    m = {s: scenes[s].meta for s in REQUIRED}
    assert m["spot_window"]["light"] == "spot"
    assert m["facing_light"]["epipole"] == "on_screen"
    assert m["facing_light"]["phase"] == {"type": "hg", "g": 0.6}
    assert m["light_behind"]["epipole"] == "behind_camera"
    assert min(m["dense"]["sigma_t_D"]) >= 5
    assert max(m["thin_haze"]["sigma_t_D"]) <= 0.1
    st = m["chromatic_back"]["sigma_t"]
    assert len(set(st)) == 3
    assert m["chromatic_back"]["phase"]["type"] == "hg" and m["chromatic_back"]["phase"]["g"] < 0
    assert len(scenes["colonnade"].scene.shapes()) >= 50
    assert len(scenes["open_fog"].scene.shapes()) == 0
    assert isinstance(m["two_lights"]["light"], list) and len(set(m["two_lights"]["light"])) >= 2
    gobo = m["gobo_spot"]["lights"]
    assert gobo[0]["type"] == "spot" and gobo[0]["texture"]["type"] == "checkerboard"
    fb = m["fog_box_inside"]
    assert fb["fog_boundary"]["type"] == "cube" and not fb["fog_boundary"]["camera_inside"]
    assert all(np.all(np.array(fb["fog_boundary"]["lo"]) < lt["position"])
               and np.all(lt["position"] < np.array(fb["fog_boundary"]["hi"]))
               for lt in fb["lights"])                        # the light inside the fog box
    fw = m["fog_box_window"]
    assert fw["fog_boundary"]["type"] == "cube" and not fw["fog_boundary"]["camera_inside"]
    assert fw["lights"][0]["type"] == "spot"
    assert not any(np.all(np.array(fw["fog_boundary"]["lo"]) < lt["position"])
                   and np.all(lt["position"] < np.array(fw["fog_boundary"]["hi"]))
                   for lt in fw["lights"])                    # the light outside the fog box
    sf, sr, sb = m["sun_forest"], m["sun_room"], m["sun_behind"]
    for sun in (sf, sr, sb):
        assert sun["light"] == "directional" and sun["fog_boundary"]["type"] == "cube"
    assert sf["epipole"] == "on_screen" and sf["fog_boundary"]["camera_inside"]
    assert sf["phase"]["type"] == "hg" and sf["phase"]["g"] > 0      # forward, into the view
    assert sum(sh.class_name() == "Cylinder" for sh in scenes["sun_forest"].scene.shapes()) >= 10
    assert len(scenes["sun_forest"].scene.shapes()) <= 40         # cheap: a few dozen shapes
    assert sr["fog_boundary"]["camera_inside"]
    assert sb["epipole"] == "behind_camera" and sb["lights"][0]["anti_epipole"] == "on_screen"
    assert not sb["fog_boundary"]["camera_inside"]
    slide = m["projector_slide"]["lights"]
    assert slide[0]["type"] == "projector" and slide[0]["texture"]["type"] == "bitmap"
    assert slide[0]["texture"]["filter_type"] == "nearest"          # hard edges


def lit_by(scene, emitter, L, pts):
    """(unoccluded, in_cone) of the points ``pts`` (N x 3) for the emitter at ``L``: a shadow
    ray through ``scene`` (stopping 0.1 % short of the light), and the emitter's own value
    there (``sample_direction``) above 0."""
    to_l = L - pts
    dist = np.linalg.norm(to_l, axis=1)
    ray = mi.Ray3f(mi.Point3f(pts.T.astype(np.float32)),
                   mi.Vector3f((to_l / dist[:, None]).T.astype(np.float32)),
                   mi.Float((dist * 0.999).astype(np.float32)))
    it = dr.zeros(mi.Interaction3f, len(pts))
    it.p = mi.Point3f(pts.T.astype(np.float32))
    _, spec = emitter.sample_direction(it, mi.Point2f(0.5, 0.5), True)
    return ~np.array(scene.ray_test(ray)), np.array(spec)[0] > 0


def test_two_lights_shafts_cross(scenes):
    """two_lights: some medium points seen by the camera are lit by both lights, some by one
    only, for each of them (the two sets of shafts overlap in the view), checked by shadow
    rays from points along the centre row of pixels."""
    sc = scenes["two_lights"]
    C = sc.camera_position()
    M = np.array(sc.sensor.world_transform().matrix, dtype=np.float64).reshape(4, 4)
    t = math.tan(math.radians(float(mi.traverse(sc.sensor)["x_fov"][0])) / 2)
    xs, ts = np.linspace(-0.9, 0.9, 64), np.linspace(2.0, 10.0, 64)
    d = (M[:3, :3] @ np.stack([xs * t, np.full_like(xs, -0.2 * t), np.ones_like(xs)])).T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = (C + ts[:, None, None] * d[None]).reshape(-1, 3)
    si = sc.scene.ray_intersect(mi.Ray3f(mi.Point3f(*map(float, C)),
                                         mi.Vector3f(d.T.astype(np.float32))))
    t_hit = np.array(dr.select(si.is_valid(), si.t, np.inf))
    visible = (ts[:, None] < t_hit[None, :]).ravel()
    lit = [np.logical_and(*lit_by(sc.scene, em, L, pts)) & visible
           for em, L in zip(sc.scene.emitters(), sc.light_positions())]
    both = lit[0] & lit[1]
    assert both.sum() > 50 and (lit[0] & ~lit[1]).sum() > 50 and (lit[1] & ~lit[0]).sum() > 50


def test_fog_box_window_shafts_enter_the_box(scenes):
    """fog_box_window: the spot outside shines into the box through the slatted window only:
    of the points inside the box within the spot's cone some are lit and some lie in the
    shadow of the wall or of a slat, and the lit ones form several separate sheets (runs along
    a vertical line of points near the box's face on the window side). Shadow rays through the
    scene without the null boundary (volpath's light passes through it)."""
    sc = scenes["fog_box_window"]
    fb = sc.meta["fog_boundary"]
    occluders = mi.load_dict({"type": "scene", **{
        f"s{k}": sh for k, sh in enumerate(sc.scene.shapes()) if sh not in sc.boundaries}})
    (em,) = sc.scene.emitters()
    (L,) = sc.light_positions()

    def lit(pts):
        return lit_by(occluders, em, L, pts)

    rng = np.random.default_rng(3)
    lo, hi = np.array(fb["lo"]), np.array(fb["hi"])
    visible, in_cone = lit(lo + (hi - lo) * rng.random((4096, 3)))
    assert (visible & in_cone).mean() > 0.1 and (~visible & in_cone).mean() > 0.1
    ys = np.linspace(lo[1] + 0.01, hi[1] - 0.01, 400)
    line = np.stack([np.full_like(ys, lo[0] + 0.3), ys, np.zeros_like(ys)], axis=1)
    visible, in_cone = lit(line)
    on = (visible & in_cone).astype(int)
    assert np.count_nonzero(np.diff(on) == 1) + on[0] >= 5      # separate sheets of light


def test_open_fog_renders_with_volpath():
    """An empty scene (medium, light, camera only) loads and renders: every pixel is sky fog."""
    scene = mi.load_file(str(SCENE_DIR / "open_fog.xml"), res=8)
    assert len(scene.shapes()) == 0
    img = np.array(mi.render(scene, spp=16))
    assert img.shape == (8, 8, 3)
    assert np.all(np.isfinite(img)) and img.mean() > 0
