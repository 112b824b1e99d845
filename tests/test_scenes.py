"""The scene set of ``mitsuba_scenes/``: every XML loads, follows the rules the pipeline and the
ground truth rely on, and its metadata JSON agrees with what Mitsuba actually loads."""
import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import epi_scatter  # noqa: F401  (selects LLVM and the variant before mitsuba/drjit)
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

SCENE_DIR = Path(__file__).resolve().parent.parent / "mitsuba_scenes"
SCENE_FILES = sorted(SCENE_DIR.glob("*.xml"))
STEMS = [p.stem for p in SCENE_FILES]

REQUIRED = ["shafts_point", "spot_window", "facing_light", "light_behind", "dense",
            "thin_haze", "chromatic_back", "colonnade", "open_fog"]
META_KEYS = {"name", "description", "stresses", "light", "camera_light_distance", "sigma_t",
             "albedo", "phase", "sigma_t_D", "epipole", "reference", "thresholds"}
BUILTIN_SHAPES = {"rectangle", "cube", "sphere", "disk", "cylinder"}
EMITTER_CLASS = {"point": "PointLight", "spot": "SpotLight"}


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
        self.medium = self.sensor.get_medium()

    def light_position(self) -> np.ndarray:
        (em,) = self.scene.emitters()
        p = mi.traverse(em)
        if "position" in p:                               # point light
            return np.array(p["position"], dtype=np.float64).ravel()
        return np.array(em.world_transform().translation(), dtype=np.float64).ravel()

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

    (sensor,) = root.findall("sensor")
    assert sensor.get("type") == "perspective"
    assert [r.get("id") for r in sensor.findall("ref") if r.get("name") == "medium"] == ["fog"]
    film = sensor.find("film")
    assert film.get("type") == "hdrfilm"
    ints = {i.get("name"): i.get("value") for i in film.findall("integer")}
    assert ints["width"] == "$res" and ints["height"] == "$res"
    assert film.find("rfilter").get("type") == "box"
    assert {s.get("name"): s.get("value") for s in film.findall("string")}["pixel_format"] == "rgb"

    emitters = root.findall("emitter")
    assert len(emitters) == 1 and emitters[0].get("type") in ("point", "spot")

    for shape in root.findall("shape"):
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
    assert len(emitters) == 1
    assert emitters[0].class_name() in EMITTER_CLASS.values()
    assert sc.sensor.class_name() == "PerspectiveCamera"
    assert sc.medium is not None and sc.medium.is_homogeneous() and sc.medium.id() == "fog"
    film = sc.sensor.film()
    assert list(film.size()) == [256, 256]
    assert film.rfilter().class_name() == "BoxFilter"
    assert sc.scene.integrator().class_name() == "VolumetricPathIntegrator"
    # The in-scatter-only variant zeroes every 'reflectance.value': one per shape.
    refl = [k for k in sc.params.keys() if k.endswith("reflectance.value")]
    assert len(refl) == len(sc.scene.shapes())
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
    assert _back_face_fraction(sc.scene, sc.light_position()) < 0.5
    assert _back_face_fraction(sc.scene, sc.camera_position()) < 0.5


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

    (em,) = sc.scene.emitters()
    assert EMITTER_CLASS[meta["light"]] == em.class_name()

    C, L = sc.camera_position(), sc.light_position()
    D = float(np.linalg.norm(L - C))
    assert abs(meta["camera_light_distance"] - D) < 1e-3

    np.testing.assert_allclose(meta["sigma_t"], sc.medium_rgb("sigma_t"), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(meta["albedo"], sc.medium_rgb("albedo"), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(meta["sigma_t_D"], np.array(meta["sigma_t"]) * D, rtol=1e-3)

    mp = mi.traverse(sc.medium)
    if meta["phase"]["type"] == "hg":
        assert abs(float(mp["phase_function.g"][0]) - meta["phase"]["g"]) < 1e-6
    else:
        assert meta["phase"] == {"type": "isotropic"}
        assert "phase_function.g" not in mp

    # Epipole class from the loaded camera (fov along x, square film).
    M = np.array(sc.sensor.world_transform().matrix, dtype=np.float64).reshape(4, 4)
    right, up, fwd = M[:3, 0], M[:3, 1], M[:3, 2]
    d = L - C
    z = d @ fwd / np.linalg.norm(fwd)
    if z <= 0:
        epipole = "behind_camera"
    else:
        t = math.tan(math.radians(float(mi.traverse(sc.sensor)["x_fov"][0])) / 2)
        x = d @ right / np.linalg.norm(right) / z / t
        y = d @ up / np.linalg.norm(up) / z / t
        epipole = "on_screen" if abs(x) < 1 and abs(y) < 1 else "off_screen"
    assert meta["epipole"] == epipole

    ref = meta["reference"]
    assert ref["resolution"] == [256, 256]
    assert ref["spp"] is None or (isinstance(ref["spp"], int) and ref["spp"] > 0)
    th = meta["thresholds"]
    assert {"relmse", "flip_mean", "reason"} <= set(th)
    assert th["relmse"] > 0 and th["flip_mean"] > 0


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


def test_open_fog_renders_with_volpath():
    """An empty scene (medium, light, camera only) loads and renders: every pixel is sky fog."""
    scene = mi.load_file(str(SCENE_DIR / "open_fog.xml"), res=8)
    assert len(scene.shapes()) == 0
    img = np.array(mi.render(scene, spp=16))
    assert img.shape == (8, 8, 3)
    assert np.all(np.isfinite(img)) and img.mean() > 0
