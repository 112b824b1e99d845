"""Step 0: scene extraction. Camera, lights and the homogeneous medium.

The Mitsuba scene itself is kept for ray tracing (Embree), camera rays and BSDFs.
Supported: one perspective camera; a homogeneous medium (isotropic or HG phase), either the
sensor's, filling the scene, or the interior of one convex null-boundary shape
(``epi_scatter.volume``); any number of ``point``, ``spot`` (textured or not) and ``projector``
emitters (``epi_scatter.lights``).
Anything else raises ``SceneError`` naming what was found and what is supported; other emitter
kinds may be ignored on request (``load_scene(..., unsupported_emitters="ignore")``), which
``SceneSetup.ignored`` records.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np


class SceneError(ValueError):
    """The scene cannot be rendered by epi_scatter (unsupported or invalid content)."""


@dataclass(frozen=True)
class Camera:
    """Perspective camera. ``to_world`` is 4x4 (camera looks along its local +z).

    ``width`` x ``height``: the pixels rendered, the film's crop window (the whole film
    without one). ``window`` = (x0, x1, y0, y1): camera-space ``x/z`` at the window's left
    and right edges (film u = 0, 1) and ``y/z`` at its top and bottom (v = 0, 1), from the
    sensor's own rays, so a crop window, ``fov_axis`` and a principal point offset are as
    Mitsuba has them. ``fov_x``: the whole film's horizontal field of view."""
    origin: np.ndarray      # (3,) world units
    to_world: np.ndarray    # (4, 4)
    fov_x: float            # degrees
    width: int
    height: int
    window: tuple = None    # (x0, x1, y0, y1), tangents of the rendered window's edges
    pixel_angle: float = None   # radians per pixel: radians(fov_x) / the whole film's width

    def on_film(self, direction) -> bool:
        """Whether world ``direction`` points through the rendered window (in front)."""
        local = np.linalg.inv(self.to_world[:3, :3]) @ np.asarray(direction, np.float64)
        if local[2] < 1e-12 * np.linalg.norm(local):
            return False
        x0, x1, y0, y1 = self.window
        x, y = local[0] / local[2], local[1] / local[2]
        return bool(min(x0, x1) <= x <= max(x0, x1) and min(y0, y1) <= y <= max(y0, y1))


@dataclass(frozen=True)
class Medium:
    """Homogeneous medium: extinction ``sigma_t`` (1/world unit, RGB), ``albedo`` (RGB), HG ``g``."""
    sigma_t: np.ndarray
    albedo: np.ndarray
    g: float = 0.0

    @property
    def sigma_s(self) -> np.ndarray:
        return self.albedo * self.sigma_t

    @property
    def grey(self) -> bool:
        """True when all channels have the same sigma_t (one set of tables serves all)."""
        return bool(np.all(self.sigma_t == self.sigma_t[0]))


@dataclass(frozen=True)
class SceneSetup:
    """Everything the stages need from a scene."""
    scene: mi.Scene
    camera: Camera
    lights: tuple           # epi_scatter.lights kinds, in the scene's order
    medium: Medium | None   # None: no medium, surfaces only
    source: str             # file name or "<dict>" / "<Scene>", for messages
    ignored: tuple = ()     # emitters of unsupported kinds left out, e.g. "'sky' (...Emitter)"
    volume: object = None   # volume.FogVolume when the fog is bounded by a shape (``scene``
                            # is then the scene without that null boundary, for every trace)

    @property
    def light(self):
        """The scene's light, when it holds exactly one (else ``SceneError``)."""
        if len(self.lights) != 1:
            raise SceneError(f"{self.source}: {len(self.lights)} lights; use SceneSetup.lights")
        return self.lights[0]

    @property
    def camera_light_distance(self) -> float:
        return float(np.linalg.norm(self.light.position - self.camera.origin))


UNSUPPORTED_EMITTERS = ("error", "ignore")


def load_scene(scene, unsupported_emitters: str | None = "error", sensor=0, **params
               ) -> SceneSetup:
    """Load ``scene`` (XML path, ``load_dict`` dict or ``mitsuba.Scene``) and extract it.

    ``unsupported_emitters``: "error" (an emitter of another kind raises ``SceneError``),
    "ignore" (left out, named in ``SceneSetup.ignored``) or None (the setting of the scene's
    epipolar integrator, else "error"). ``sensor``: the camera, a sensor index or a
    ``mitsuba.Sensor`` (``extract``). ``params`` replace the XML's ``<default>`` values (e.g.
    ``res=64``); a ``res`` that the file does not use (no ``$res``) resizes its films instead:
    ``res`` pixels wide, the height in proportion (``_resized``).
    """
    if unsupported_emitters not in (*UNSUPPORTED_EMITTERS, None):
        raise ValueError(f"unsupported_emitters={unsupported_emitters!r}: supported: "
                         f"{', '.join(UNSUPPORTED_EMITTERS)}")
    ignore = None if unsupported_emitters is None else unsupported_emitters == "ignore"
    if isinstance(scene, mi.Scene):
        return extract(scene, "<Scene>", ignore, sensor)
    if isinstance(scene, dict):
        _check_dict(scene)
        try:
            return extract(mi.load_dict(scene, optimize=False), "<dict>", ignore, sensor)
        except SceneError:
            raise
        except Exception as exc:  # Mitsuba's own parse errors
            raise SceneError(f"scene dict could not be loaded: {exc}") from exc
    path = os.fspath(scene)
    if not os.path.isfile(path):
        raise SceneError(f"scene file not found: {path}")
    params = {k: str(v) for k, v in params.items()}
    try:
        try:
            loaded = mi.load_file(path, optimize=False, **params)
        except RuntimeError as exc:
            if "res" not in params or "unused parameters" not in str(exc) or \
                    f"$res={params['res']}" not in str(exc):
                raise
            loaded = _resized(path, params)
    except SceneError:
        raise
    except Exception as exc:
        raise SceneError(f"{path}: Mitsuba could not load the scene: {exc}") from exc
    return extract(loaded, path, ignore, sensor)


def _resized(path: str, params: dict) -> mi.Scene:
    """The scene file ``path``, whose films do not use ``$res``, loaded (``optimize=False``)
    with every film resized to ``res`` pixels wide and the height that keeps its aspect
    (rounded, at least 1); a film with a crop window is refused (its window would not fit)."""
    import mitsuba.parser as parser
    res = int(params.pop("res"))
    config = parser.ParserConfig(mi.variant())
    config.merge_meshes = config.merge_equivalent = False
    state = parser.parse_file(config, path, **params)
    for node in state.nodes:
        if node.type == mi.ObjectType.Film:
            film = node.props
            if any(k.startswith("crop_") for k in film.keys()):
                raise SceneError(f"{path}: res={res}: the film has a crop window and does not "
                                 "use $res; set its size in the file")
            w, h = int(film.get("width", 768)), int(film.get("height", 576))   # hdrfilm's
            film["width"], film["height"] = res, max(1, round(res * h / w))
    parser.transform_all(config, state)
    saved = mi.FileResolver(mi.file_resolver())
    mi.file_resolver().prepend(os.path.dirname(os.path.abspath(path)))   # as load_file does
    try:
        return parser.instantiate(config, state)
    finally:
        mi.set_file_resolver(saved)


def _check_dict(d: dict, where: str = "scene dict") -> None:
    """Refuse None entries (mitsuba.load_dict crashes the process on them)."""
    for k, v in d.items():
        if v is None:
            raise SceneError(f"{where}: entry '{k}' is None; remove it or give a plugin dict")
        if isinstance(v, dict):
            _check_dict(v, f"{where}['{k}']")


_OPAQUE: dict = {}   # (type, value) -> opaque array; a new frame brings new values
OPAQUE_KEPT = 4096


def opaque(x, cls=None):
    """A per-frame scalar as an opaque Dr.Jit value of type ``cls`` (default mi.Float): a
    kernel reads it instead of holding it as a literal, so that the next frame (another camera,
    light or slice layout) reuses the compiled kernel instead of compiling it again (about
    50 ms each here). The same value is made opaque once (each is a copy to the device) and
    handed out as a new reference."""
    cls = cls or mi.Float
    x = int(x) if dr.is_integral_v(cls) else float(x)
    key = (cls, x.hex() if isinstance(x, float) else x)
    v = _OPAQUE.get(key)
    if v is None:
        if len(_OPAQUE) >= OPAQUE_KEPT:
            _OPAQUE.clear()
        v = _OPAQUE[key] = dr.opaque(cls, x)
    return cls(v)


def recurring(size: int) -> int:
    """``size`` rounded up to a power of two, for an array that a kernel scatters to: the
    kernel holds its target's size as a literal, and a size that recurs across frames lets a
    new frame reuse the compiled kernel (as ``opaque`` does for scalars)."""
    return 1 << max(size - 1, 0).bit_length()


def divide(index: mi.UInt32, d: int, end: int):
    """``(index // d, index % d)`` for indices below ``end``, with ``d`` opaque: divided in
    float32 and corrected in integers (exact below 2^21; beyond it the integer division by
    the literal ``d``, compiled per value). A vector integer division by an opaque value would
    be scalar code."""
    if end >= 1 << 21:
        return index // d, index % d
    q = mi.UInt32(dr.floor((mi.Float(index) + 0.5) * opaque(1.0 / d)))
    return q, index - q * opaque(d, mi.UInt32)


def vec3(x, cls=None):
    """A numpy 3-vector as an opaque (``opaque``) Dr.Jit array of type ``cls`` (default
    mi.Vector3f)."""
    return (cls or mi.Vector3f)(*(opaque(c) for c in np.asarray(x).ravel()[:3]))


def read_vector(x) -> np.ndarray:
    """A Mitsuba parameter (scalar or 3-vector) as a numpy 3-vector (a scalar repeated)."""
    a = np.asarray(x, dtype=np.float64).ravel()
    return np.repeat(a, 3) if a.size == 1 else a[:3]


def corners(bbox, hi=None) -> np.ndarray:
    """The 8 corners (8 x 3, float64) of a Mitsuba bounding box, or of the box ``[bbox,
    hi]`` given by its least and greatest corner."""
    lo, hi = (bbox.min, bbox.max) if hi is None else (bbox, hi)
    return np.array([[(lo, hi)[k >> i & 1][i] for i in range(3)] for k in range(8)],
                    np.float64)


def read_matrix(transform) -> np.ndarray:
    return np.asarray(transform.matrix, dtype=np.float64).reshape(-1, 4, 4)[0]


SENSOR_REFUSED = {   # why, by class name
    "ThinLensCamera": "a 'thinlens' (depth of field) sends its rays from the whole aperture, "
                      "and the epipolar slices need one centre of projection; a pinhole "
                      "render would silently lose the defocus. Use 'perspective' with the "
                      "same fov, to_world and film (the image in focus)",
    "OrthographicCamera": "an 'orthographic' camera's rays are parallel, and the epipolar "
                          "slices need one centre of projection; a distant 'perspective' "
                          "camera with a small fov comes close"}


def _camera(s, source) -> Camera:
    """The perspective ``Camera`` of sensor ``s``: its film's crop window, its field of view
    and window (``Camera``) from Mitsuba's own rays through the window's corners."""
    kind = s.class_name()
    if kind != "PerspectiveCamera":
        why = SENSOR_REFUSED.get(kind)
        raise SceneError(f"{source}: sensor is a {kind}; only 'perspective' is supported"
                         + (f": {why}" if why else ""))
    m = read_matrix(s.world_transform())
    film = s.film()
    w, h = (int(v) for v in film.crop_size())
    ray, _ = s.sample_ray(0.0, 0.0, mi.Point2f(mi.Float(0.0, 1.0), mi.Float(0.0, 1.0)),
                          mi.Point2f(0.5))
    local = np.linalg.inv(m[:3, :3]) @ np.array(ray.d, np.float64)      # 3 x 2 corners
    x, y = local[0] / local[2], local[1] / local[2]
    fov_x = float(mi.traverse(s)["x_fov"][0])
    return Camera(origin=m[:3, 3].copy(), to_world=m, fov_x=fov_x, width=w, height=h,
                  window=(float(x[0]), float(x[1]), float(y[0]), float(y[1])),
                  pixel_angle=math.radians(fov_x) / int(film.size()[0]))


def read_medium(med, source, what: str = "the camera's medium") -> Medium | None:
    """The homogeneous Mitsuba medium ``med`` (None: None); ``what`` names it in errors."""
    if med is None:
        return None
    if not med.is_homogeneous():
        raise SceneError(f"{source}: {what} is heterogeneous; "
                         "only 'homogeneous' media are supported")
    p = mi.traverse(med)
    scale = float(p["scale"]) if "scale" in p else 1.0
    sigma_t = read_vector(p["sigma_t.value.value"]) * scale
    albedo = read_vector(p["albedo.value.value"])
    g = float(p["phase_function.g"][0]) if "phase_function.g" in p else 0.0
    if not np.all(np.isfinite(sigma_t)) or np.any(sigma_t < 0):
        raise SceneError(f"{source}: medium sigma_t must be finite and >= 0, got {sigma_t}")
    if not np.all(np.isfinite(albedo)) or np.any((albedo < 0) | (albedo > 1)):
        raise SceneError(f"{source}: medium albedo must lie in [0, 1], got {albedo}")
    if not abs(g) < 1:
        raise SceneError(f"{source}: HG asymmetry g must satisfy |g| < 1, got {g}")
    phase = med.phase_function().class_name()
    if phase not in ("HGPhaseFunction", "IsotropicPhaseFunction"):
        raise SceneError(f"{source}: phase function {phase} is not supported (isotropic, hg)")
    return Medium(sigma_t, albedo, g)


def extract(scene: mi.Scene, source: str = "<Scene>", ignore_unsupported: bool | None = False,
            sensor=0) -> SceneSetup:
    """Camera, lights and medium of a loaded Mitsuba scene (see module docstring).

    ``ignore_unsupported`` None: the setting of the scene's epipolar integrator (else False).
    ``sensor``: the camera, an index into ``scene.sensors()`` or a ``mitsuba.Sensor``; for
    another than the first, ``SceneSetup.scene`` is a copy of the scene with that sensor
    alone (``volume.scene_copy``)."""
    from .integrator import settings_in
    from .lights import extract_lights    # the light kinds and the volume read this module
    from .volume import bounded_fog, check_lights, occluder_scene, scene_copy
    sensors = scene.sensors()
    if isinstance(sensor, int) and not 0 <= sensor < len(sensors):
        raise SceneError(f"{source}: sensor {sensor} asked for, the scene has {len(sensors)} "
                         "sensors")
    sensor = sensors[sensor] if isinstance(sensor, int) else sensor
    if not sensors or sensor is not sensors[0]:
        scene = scene_copy(scene, sensor)
    if ignore_unsupported is None:
        own = settings_in(scene)
        ignore_unsupported = own is not None and own.unsupported_emitters == "ignore"
    camera = _camera(sensor, source)
    volume = bounded_fog(scene, source)
    lights, ignored = extract_lights(scene, source, ignore_unsupported)
    if volume is None:
        medium = read_medium(scene.sensors()[0].get_medium(), source)
        check_lights(None, lights, source, medium is not None and np.any(medium.sigma_t > 0))
        return SceneSetup(scene, camera, lights, medium, source, ignored)
    check_lights(volume, lights, source)
    return SceneSetup(occluder_scene(scene, volume), camera, lights, volume.medium, source,
                      ignored, volume)
