"""Deterministic single-scattering oracle: the noise-free per-pixel reference (docs/design.md §5).

For every camera ray (Mitsuba's own sensor rays, so the near/far clip and the pixel mapping are
exactly those of volpath) the oracle computes

* the **in-scatter**, summed over every emitter of the Mitsuba scene (``scene_lights``:
  ``point``, ``spot`` with or without a ``texture``, ``projector``, ``directional``; any other
  kind is an error), for the delta-position lights by quadrature in the angle ``gamma`` at
  that light (docs/design.md §1-§2) -- the change of variable ``t -> gamma`` *is* equiangular
  sampling around each light, so the integrand is smooth and bounded -- with ``steps``
  midpoints over ``[0, gamma_max]``::

      L_in = sum_lights sigma_s / (D sin beta) * sum_j rho(beta + gamma_j)
                 exp(-sigma_t (t_j + d_j')) * V(x_j) * E(x_j) d_j^2 * dgamma

  ``t_j = D sin(gamma_j) / sin(beta + gamma_j)``, ``d_j = D sin(beta) / sin(beta + gamma_j)``,
  ``x_j = o + t_j w``, ``d_j' = d_j (1 - eps)`` (see below); ``V`` is exact
  (``scene.ray_test`` from ``x_j`` to the light) and ``E(x_j)`` is the light's emitted value at
  ``x_j`` as Mitsuba itself computes it (``emitter.sample_direction``: intensity x spot falloff
  x texture / d^2, or the projector's ``pi scale E(uv) / (z^2 cos)``), so ``E d^2`` is the
  ``I w_spot`` of docs/design.md §2 with any texture included, never re-implemented here;
* for a **directional** light (the sun; fog bounded by a shape only, see below) by a midpoint
  quadrature in ``t`` with ``steps`` points over the camera ray's inside part
  ``[t_in, t_out]`` (there is no light position to crowd the points around, and the integrand
  is bounded)::

      L_in = sigma_s rho(theta) * sum_j E V(x_j) exp(-sigma_t ((t_j - t_in) + l(x_j))) dt

  ``cos(theta) = w . a`` with ``a`` the unit vector towards the sun, constant along the ray;
  ``E`` the irradiance as Mitsuba's ``sample_direction`` returns it; ``V`` a ``ray_test``
  towards the sun up to Mitsuba's own far point (``ds.dist = 2 max(R, |x - c|)``, R, c the
  scene's bounding sphere: beyond every shape), where volpath's shadow ray ends too; ``l(x)``
  the length of that ray inside the fog. A directional light in a fog that fills the scene
  (the sensor's medium, no bound) is refused (``OracleSceneError``): volpath would attenuate
  it over ``2 max(R, |x - c|)``, a figure of the scene's size;
* the **surface** term of the first hit, per light: ``exp(-sigma_t t_s) * f_r cos * E(x_s) *
  exp(-sigma_t d (1 - eps)) * V`` with ``f_r cos`` from the Mitsuba BSDF and ``E`` from the
  emitter's ``sample_direction`` (exactly what volpath's emitter sampling evaluates).

``D``, ``beta`` and ``t`` are measured from the camera ray's origin ``o`` (Mitsuba moves it by
the near clip) and ``gamma_max = gamma(beta, min(t_surface, ray.maxt))`` (``ray.maxt`` is the far
clip, where volpath stops too; ``pi - beta`` in the limit of an infinite far clip).

HG convention (checked against Mitsuba's ``hg`` plugin in ``tests/test_oracle.py``): the
scattering angle ``theta = beta + gamma`` is the angle between the view direction ``w`` and the
direction from the medium point to the light, so ``theta = 0`` is light coming straight at the
camera, i.e. forward scattering, the peak of ``rho`` for ``g > 0``.  In Mitsuba's terms
``cos(theta) = -dot(mei.wi, wo)`` (``wi`` points back to the camera, ``wo`` to the light).

**Mitsuba's shadow-ray epsilon.** Mitsuba's shadow rays (``Interaction.spawn_ray_to``) end
``ShadowEpsilon = 8.94e-4`` (relative) short of the light, and volpath's transmittance estimate
covers only that shortened segment: its light-path transmittance is ``exp(-sigma_t d (1 - eps))``,
not ``exp(-sigma_t d)`` -- a relative excess of about ``sigma_t d * 8.9e-4`` (0.25 % in the
red channel of ``chromatic_back``, where the physical oracle was found darker than volpath by
that amount; on a single ray with sigma_t = 2 at distance 1 from a point light: -0.26 %,
z = -7.5, with 67 M samples; +0.01 %, z = 0.5, with the epsilon and 268 M other samples). The
oracle follows Mitsuba by default (``shadow_epsilon=None``); ``shadow_epsilon=0`` gives the
physical integral of docs/design.md §2. The camera segment ``exp(-sigma_t t)`` is not affected.

``subpixels = n`` averages an ``n x n`` grid of stratified (cell-centre) positions per pixel,
which integrates the same pixel footprint as volpath with the ``box`` filter; ``n = 1`` is the
pixel-centre image. The surface term may use a finer grid (``surface_subpixels``, two rays per
sample), and ``refine`` recomputes the pixels whose sub-samples are not close to a plane, or
whose neighbours the planes do not predict (edges, shadow boundaries, also an edge that runs
between the sub-samples along a pixel border), with a Fibonacci lattice of many more points
(see ``render_oracle`` and ``refine_flags``). All the per-step work runs in one symbolic ``dr.while_loop`` per launch;
sums are float64 (geometry, phase and transmittance in float64, ray tracing in float32).

A ray whose centre passes exactly through the light (``sin beta = 0``) has an infinite
in-scatter; ``sin beta`` is clamped to ``1e-12`` there (such pixels are "light core" pixels,
excluded from statistical comparisons, see ``validation.agreement``).

``inscatter_brute_force`` is an independent numpy quadrature in ``t`` (no visibility) next to
the fast one, for the tests.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

import epi_scatter  # noqa: F401  (selects LLVM and the Mitsuba variant before drjit)
import drjit as dr
import mitsuba as mi
import numpy as np

DEFAULT_STEPS = 1024
#: largest number of lanes (rays) of one launch; each lane holds a few dozen float64 values
MAX_LANES = 1 << 20
#: the shadow ray from a medium point stops this fraction short of the light
SHADOW_SHORTEN = 1e-4
SIN_BETA_MIN = 1e-12
#: relative deviation of a pixel's sub-samples from a plane above which ``refine`` recomputes it
REFINE_TOL = 0.02


@dataclass(frozen=True)
class OracleImages:
    """Oracle radiance, HxWx3 float32 each: ``full = inscatter + surface``."""
    full: np.ndarray
    inscatter: np.ndarray
    surface: np.ndarray
    steps: int
    subpixels: int            # in-scatter grid per pixel (n x n)
    surface_subpixels: int    # surface-term grid per pixel
    refine: int
    refine_tol: float
    shadow_epsilon: float     # light-path transmittance over (1 - eps) d, see module doc
    refined_pixels: dict      # term -> number of pixels recomputed on the fine grid
    seconds: float


def mitsuba_shadow_epsilon() -> float:
    """Mitsuba's ``math::ShadowEpsilon`` (8.94e-4 in single precision), see module docstring."""
    return float(mi.math.ShadowEpsilon)


def hg_phase(cos_theta, g: float):
    """Henyey-Greenstein ``rho(theta)`` (1/sr); ``theta = 0`` forward. numpy or Dr.Jit input."""
    if g == 0.0:
        return cos_theta * 0.0 + 1.0 / (4.0 * math.pi)
    denom = 1.0 + g * g - 2.0 * g * cos_theta
    if isinstance(denom, np.ndarray) or np.isscalar(denom):
        return (1.0 - g * g) / (4.0 * math.pi * denom * np.sqrt(denom))
    return (1.0 - g * g) / (4.0 * math.pi * denom * dr.sqrt(denom))


def subpixel_offsets(n: int) -> list[tuple[float, float]]:
    """Cell centres of an ``n x n`` grid in the unit pixel, row-major."""
    if n < 1:
        raise ValueError(f"subpixels must be >= 1, got {n}")
    c = [(i + 0.5) / n for i in range(n)]
    return [(ox, oy) for oy in c for ox in c]


def fibonacci_nearest(n: int) -> int:
    """The Fibonacci number (>= 2) nearest to ``n`` (the larger one on a tie)."""
    a, b = 1, 2
    while b < n:
        a, b = b, a + b
    return a if a >= 2 and n - a < b - n else b


def lattice_offsets(n_points: int) -> np.ndarray:
    """Fibonacci lattice of ``n_points`` (a Fibonacci number) points in the unit pixel.

    ``x_i = (i + 1/2) / N``, ``y_i = ((i F' mod N) + 1/2) / N`` with ``F'`` the previous
    Fibonacci number: a rank-1 lattice whose projections on both axes are the ``N`` midpoints,
    so an edge along a pixel row or column is integrated to within ``1 / (2N)`` of its jump
    (an ``n x n`` grid: ``1 / (2n)``) -- the refinement grid of ``render_oracle``.
    """
    a, b = 1, 1
    while b < n_points:
        a, b = b, a + b
    if b != n_points:
        raise ValueError(f"lattice_offsets: {n_points} is not a Fibonacci number")
    i = np.arange(n_points)
    return np.column_stack([(i + 0.5) / n_points, ((i * a) % n_points + 0.5) / n_points])


def camera_rays(setup, pixels, ox, oy):
    """Sensor rays through the points ``(x + ox, y + oy)`` (pixel units) of pixels ``pixels``.

    ``pixels``: flat indices ``i = y * W + x`` (``y = 0`` is the top row of ``mi.render``'s
    image); ``ox``, ``oy``: offsets in ``[0, 1)``, arrays of the same length (numpy).
    """
    W, H = setup.camera.width, setup.camera.height
    pixels = np.asarray(pixels, dtype=np.int64)
    px = (pixels % W + np.asarray(ox, np.float64)) / W
    py = (pixels // W + np.asarray(oy, np.float64)) / H
    sensor = setup.scene.sensors()[0]
    n = len(pixels)
    ray, _ = sensor.sample_ray(dr.zeros(mi.Float, n), dr.full(mi.Float, 0.5, n),
                               mi.Point2f(mi.Float(px.astype(np.float32)),
                                          mi.Float(py.astype(np.float32))),
                               mi.Point2f(0.5, 0.5))
    return ray


#: Mitsuba emitter classes the oracle integrates (delta-position lights and the sun), by their
#: plugin name
EMITTER_KINDS = {"PointLight": "point", "SpotLight": "spot", "Projector": "projector",
                 "DirectionalEmitter": "directional"}


class OracleSceneError(ValueError):
    """The scene cannot be integrated by the oracle (unsupported or invalid content)."""


@dataclass(frozen=True)
class OracleLight:
    """One emitter of the Mitsuba scene: the emitter itself (its value at a point is always
    Mitsuba's own ``sample_direction``), its kind and its position (a delta-position light) or
    the direction its light travels (``directional``: the sun, at no position)."""
    emitter: object         # mi.Emitter
    kind: str               # "point", "spot", "projector" or "directional"
    id: str
    position: np.ndarray | None          # (3,) float64; None for the sun
    direction: np.ndarray | None = None  # (3,) float64 unit, the sun's only


@dataclass(frozen=True)
class OracleCamera:
    """Perspective camera (``to_world`` 4x4, looks along local +z; ``fov_x`` in degrees)."""
    origin: np.ndarray
    to_world: np.ndarray
    fov_x: float
    width: int
    height: int


@dataclass(frozen=True)
class OracleMedium:
    """The sensor's homogeneous medium: ``sigma_t`` (effective, RGB), ``albedo`` (RGB), HG ``g``."""
    sigma_t: np.ndarray
    albedo: np.ndarray
    g: float = 0.0

    @property
    def sigma_s(self) -> np.ndarray:
        return self.albedo * self.sigma_t


@dataclass(frozen=True)
class OracleSetup:
    """What the oracle reads of a scene: ``scene`` (ray tracing, BSDFs, sensor rays and the
    emitters), ``camera`` and ``medium``, made by ``load_setup`` (``oracle_setup`` reads
    another reader's setup again from its Mitsuba scene)."""
    scene: object           # mi.Scene
    camera: OracleCamera
    medium: OracleMedium | None
    source: str = "<Scene>"


def _rgb(x) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).ravel()
    return np.repeat(a, 3) if a.size == 1 else a[:3]


def _matrix(transform) -> np.ndarray:
    return np.asarray(transform.matrix, dtype=np.float64).reshape(-1, 4, 4)[0]


def emitter_position(emitter) -> np.ndarray:
    """Position of a point (``position``), spot or projector (``to_world`` translation)."""
    p = mi.traverse(emitter)
    if "position" in p:
        return _rgb(p["position"])
    return _matrix(p["to_world"])[:3, 3].copy()


def sun_direction(emitter) -> np.ndarray:
    """The unit direction in which a ``directional`` emitter's light travels, as Mitsuba's
    ``sample_direction`` gives it (``-ds.d`` at any point; ``direction`` or ``to_world``'s
    +z in the scene file)."""
    ds, _ = emitter.sample_direction(dr.zeros(mi.Interaction3f, 1), mi.Point2f(0.5, 0.5), True)
    d = -np.asarray(ds.d, dtype=np.float64).reshape(3)
    return d / np.linalg.norm(d)


def scene_lights(scene, source: str = "<Scene>") -> list[OracleLight]:
    """Every emitter of ``scene`` as an ``OracleLight``, in the scene's order.

    Raises ``OracleSceneError`` naming an emitter of another kind (area, envmap, constant,
    ...): the oracle integrates delta-position lights and directional ones (``sun_direction``)
    only."""
    out = []
    for e in scene.emitters():
        kind = EMITTER_KINDS.get(e.class_name())
        if kind is None:
            raise OracleSceneError(
                f"{source}: emitter '{e.id()}' is a {e.class_name()}; the oracle integrates "
                "point, spot, projector and directional emitters only")
        if kind == "directional":
            out.append(OracleLight(e, kind, e.id(), None, sun_direction(e)))
            continue
        pos = emitter_position(e)
        if not np.all(np.isfinite(pos)):
            raise OracleSceneError(f"{source}: emitter '{e.id()}' position must be finite, "
                                   f"got {pos}")
        out.append(OracleLight(e, kind, e.id(), pos))
    return out


def _oracle_camera(scene, source) -> OracleCamera:
    sensors = scene.sensors()
    if len(sensors) != 1:
        raise OracleSceneError(f"{source}: expected one sensor, found {len(sensors)}")
    s = sensors[0]
    if s.class_name() != "PerspectiveCamera":
        raise OracleSceneError(f"{source}: sensor is a {s.class_name()}; only 'perspective' "
                               "is supported")
    m = _matrix(s.world_transform())
    w, h = (int(v) for v in s.film().size())
    return OracleCamera(m[:3, 3].copy(), m, float(mi.traverse(s)["x_fov"][0]), w, h)


def _oracle_medium(sensor, source) -> OracleMedium | None:
    med = sensor.get_medium()
    return None if med is None else _medium_of(med, source, "the camera's medium")


def _medium_of(med, source, what) -> OracleMedium:
    if not med.is_homogeneous():
        raise OracleSceneError(f"{source}: {what} is heterogeneous; only "
                               "'homogeneous' media are supported")
    phase = med.phase_function().class_name()
    if phase not in ("HGPhaseFunction", "IsotropicPhaseFunction"):
        raise OracleSceneError(f"{source}: phase function {phase} is not supported "
                               "(isotropic, hg)")
    p = mi.traverse(med)
    scale = float(p["scale"]) if "scale" in p else 1.0
    sigma_t = _rgb(p["sigma_t.value.value"]) * scale
    albedo = _rgb(p["albedo.value.value"])
    g = float(p["phase_function.g"][0]) if "phase_function.g" in p else 0.0
    if not np.all(np.isfinite(sigma_t)) or np.any(sigma_t < 0):
        raise OracleSceneError(f"{source}: medium sigma_t must be finite and >= 0, got {sigma_t}")
    return OracleMedium(sigma_t, albedo, g)


def load_setup(scene, **params) -> OracleSetup:
    """Load ``scene`` (XML path, ``load_dict`` dict or ``mitsuba.Scene``; ``optimize=False``)
    for the oracle and the ground truth, independently of the renderer's scene extraction.

    ``params`` replace the XML's ``<default>`` values (e.g. ``res=64``). The emitters are
    checked (``scene_lights``) but stay in the Mitsuba scene, where the oracle reads them."""
    if isinstance(scene, mi.Scene):
        loaded, source = scene, "<Scene>"
    elif isinstance(scene, dict):
        source = "<dict>"
        try:
            loaded = mi.load_dict(scene, optimize=False)
        except Exception as exc:  # Mitsuba's own parse errors
            raise OracleSceneError(f"scene dict could not be loaded: {exc}") from exc
    else:
        source = os.fspath(scene)
        if not os.path.isfile(source):
            raise OracleSceneError(f"scene file not found: {source}")
        try:
            loaded = mi.load_file(source, optimize=False,
                                  **{k: str(v) for k, v in params.items()})
        except Exception as exc:
            raise OracleSceneError(f"{source}: Mitsuba could not load the scene: {exc}") from exc
    return _setup_of(loaded, source)


def _setup_of(scene, source) -> OracleSetup:
    lights = scene_lights(scene, source)
    medium = _oracle_medium(scene.sensors()[0], source)
    _check_sun(lights, fog_bounds(scene, source), medium, source)
    return OracleSetup(scene, _oracle_camera(scene, source), medium, source)


def _check_sun(lights, bounds, medium, source) -> None:
    """A directional light in a fog that fills the scene (the sensor's medium, no bound) is
    refused: that sun is extinguished at infinity, and Mitsuba's volpath attenuates it over
    ``2 max(R, |x - c|)`` instead (R, c: the scene's bounding sphere), a figure of the scene's
    size, not of the fog."""
    if bounds is not None or medium is None:
        return
    for light in lights:
        if light.kind == "directional":
            raise OracleSceneError(
                f"{source}: emitter '{light.id}' is a DirectionalEmitter in a fog that fills "
                "the scene (the sensor's medium, no bound); bound the fog by a closed convex "
                "shape with a null BSDF and the medium as its interior (the sensor references "
                "it only when the camera is inside)")


def oracle_setup(setup) -> OracleSetup:
    """What the oracle integrates for ``setup``: an ``OracleSetup`` as it is; another object
    with a Mitsuba ``scene`` and a ``source`` (e.g. the renderer's ``SceneSetup`` of a fog that
    fills the scene) read again from that scene, so that the fog, its bound, the camera and the
    lights are the Mitsuba scene's own, never another reader's summary of them.

    Raises ``OracleSceneError`` for an object whose fog is bounded by a shape (a ``volume``
    that is not None): the renderer's ``scene`` is then a copy without the null boundary, in
    which the oracle would see a fog filling all space or none at all (with a light outside
    the bound it came out 2-5x too dark). Give the oracle ``load_setup`` of the scene, or
    ``file_setup(setup)`` when it was loaded from a file."""
    if isinstance(setup, OracleSetup):
        return setup
    source = str(getattr(setup, "source", "<Scene>"))
    if getattr(setup, "volume", None) is not None:
        raise OracleSceneError(
            f"{source}: this setup's fog is bounded by a shape and its scene is a copy without "
            "that null boundary, where the oracle would integrate another fog; give the oracle "
            "validation.oracle.load_setup(<the scene file or dict>), or file_setup(setup)")
    return _setup_of(setup.scene, source)


def file_setup(setup) -> OracleSetup:
    """``load_setup`` of the scene file that ``setup`` (e.g. the renderer's ``SceneSetup``)
    was loaded from, ``setup.source``, at its film size and camera (checked; ``res`` is passed
    only when the file's own size differs)."""
    source = getattr(setup, "source", None)
    if not isinstance(source, (str, os.PathLike)) or not os.path.isfile(source):
        raise OracleSceneError(f"{source}: not a scene file; give the oracle "
                               "validation.oracle.load_setup(<the scene file or dict>)")
    size = (setup.camera.width, setup.camera.height)
    out = load_setup(source)
    if (out.camera.width, out.camera.height) != size:
        out = load_setup(source, res=size[0])
    if ((out.camera.width, out.camera.height) != size
            or not np.allclose(out.camera.to_world, setup.camera.to_world, atol=1e-6)):
        raise OracleSceneError(f"{source}: loaded again, its camera ({out.camera.width}x"
                               f"{out.camera.height}) is not the setup's ({size[0]}x{size[1]})")
    return out


def emitted(light: OracleLight, p, time=None, wavelengths=None, active=True):
    """Mitsuba's value of ``light`` at the points ``p`` (mi.Point3f): ``(ds, spec)`` of the
    emitter's own ``sample_direction``, ``spec`` = intensity x angular falloff x texture / d^2
    (spot), ``pi scale E(uv) / (z_local^2 cos)`` (projector), ``I / d^2`` (point), 0 outside a
    cone or a projector's frame; ``ds.dist`` is the distance Mitsuba divided by."""
    it = dr.zeros(mi.Interaction3f, dr.width(p))
    it.p = p
    if time is not None:
        it.time = time
    if wavelengths is not None:
        it.wavelengths = wavelengths
    return light.emitter.sample_direction(it, mi.Point2f(0.5, 0.5), active)


@dataclass(frozen=True)
class FogBounds:
    """Fog bounded by a closed convex shape with a ``null`` BSDF and an ``interior``
    homogeneous medium (docs/design.md §4): in-scatter only inside, attenuation only over the inside
    part of each path. ``shell``: a scene of that shape alone (entry and exit distances);
    ``occluders``: a scene of every other shape (visibility and first surfaces: a null surface
    stops nothing); ``medium``: its interior medium."""
    shell: object
    occluders: object
    medium: OracleMedium
    shape_id: str
    camera_inside: bool


#: the last scene's fog geometry: {"scene": scene, "geometry": ... | None}. One scene only:
#: an entry holds its scene (and the shell and occluder scenes) alive, and Dr.Jit traces every
#: live shape in each symbolic call of every later kernel of the process (32 kept scenes made
#: a 24x24 volpath render 0.3 s -> 23 s)
_FOG_BOUNDS: dict = {}


def fog_bounds(scene, source: str = "<Scene>") -> FogBounds | None:
    """The ``FogBounds`` of ``scene``, or None when no shape has a medium (the fog, if any, is
    the sensor's and fills all space). Raises ``OracleSceneError`` for media the oracle
    cannot integrate: several bounding shapes, a medium on a non-null shape, a null shape
    without an interior medium or with an exterior one, a sensor medium other than the
    interior one, or a camera inside the shape whose sensor does not reference the medium."""
    if _FOG_BOUNDS.get("scene") is not scene:
        _FOG_BOUNDS.clear()             # the old scene's shapes go before the new are built
        _FOG_BOUNDS.update(scene=scene, geometry=_fog_geometry(scene, source))
    if _FOG_BOUNDS["geometry"] is None:
        return None
    shell, occ, sh, inside = _FOG_BOUNDS["geometry"]
    # the medium is read now (a traverse update of its parameters is seen), the rest is kept
    medium = _medium_of(sh.interior_medium(), source, f"the interior of '{sh.id()}'")
    return FogBounds(shell, occ, medium, sh.id(), inside)


def _fog_geometry(scene, source):
    """``(shell scene, occluder scene, boundary shape, camera inside)`` or None, see
    ``fog_bounds`` (which checks what this finds)."""
    shells, others = [], []
    for sh in scene.shapes():
        null = sh.bsdf() is not None and sh.bsdf().class_name() == "Null"
        inner, outer = sh.interior_medium(), sh.exterior_medium()
        if not null and (inner is not None or outer is not None):
            raise OracleSceneError(f"{source}: shape '{sh.id()}' has a medium but a "
                                   f"{sh.bsdf().class_name()} BSDF; only null boundaries "
                                   "bound a fog that lights shine through")
        if null:
            if inner is None or outer is not None:
                raise OracleSceneError(f"{source}: null shape '{sh.id()}' must have an "
                                       "interior medium and no exterior one")
            shells.append(sh)
        else:
            others.append(sh)
    if not shells:
        return None
    if len(shells) > 1:
        raise OracleSceneError(f"{source}: {len(shells)} fog boundaries "
                               f"({', '.join(sh.id() for sh in shells)}); the oracle "
                               "handles one closed convex boundary")
    (sh,) = shells
    _medium_of(sh.interior_medium(), source, f"the interior of '{sh.id()}'")
    ids = {o: o.id() for o in [sh, *others]}      # load_dict renames by its keys
    shell = mi.load_dict({"type": "scene", "shell": sh})
    occ = mi.load_dict({"type": "scene", **{f"s{k}": o for k, o in enumerate(others)}})
    for o, name in ids.items():
        o.set_id(name)
    sensor = scene.sensors()[0]
    origin = mi.Point3f(*[float(v) for v in
                          np.asarray(_matrix(sensor.world_transform()))[:3, 3]])
    t_in, t_out = _segment_inside(shell, origin, mi.Vector3f(0.0, 0.0, 1.0),
                                  mi.Float64(math.inf))
    inside = bool(dr.all(t_in == 0) and dr.all(t_out > 0))
    cam_med = sensor.get_medium()
    if (cam_med is not None) != inside or (inside and cam_med != sh.interior_medium()):
        raise OracleSceneError(
            f"{source}: the camera is {'inside' if inside else 'outside'} the fog "
            f"boundary '{sh.id()}', so the sensor must {'' if inside else 'not '}"
            "reference its interior medium")
    return shell, occ, sh, inside


def _segment_inside(shell, o, d, length):
    """Distances ``(t_in, t_out)`` (Float64) along the rays ``o + t d`` (d unit), clipped to
    ``[0, length]``, between which they are inside the closed convex ``shell``: the first hit
    is an exit (back face: the origin is inside, ``t_in = 0``) or an entry followed by an
    exit found by a second ray from there. ``t_out - t_in`` is the inside length (0 outside)."""
    F64 = mi.Float64
    s1 = shell.ray_intersect(mi.Ray3f(o, d))
    h1 = s1.is_valid()
    leaving = h1 & (dr.dot(s1.n, d) > 0)
    entering = h1 & ~leaving
    s2 = shell.ray_intersect(s1.spawn_ray(d), entering)
    t1 = F64(s1.t)
    t2 = t1 + F64(dr.norm(s2.p - s1.p))
    t_in = dr.select(leaving, 0.0, dr.select(entering, t1, length))
    t_out = dr.select(leaving, t1, dr.select(entering & s2.is_valid(), t2, t_in))
    return dr.minimum(t_in, length), dr.minimum(t_out, length)


def _lights_of(setup) -> list[OracleLight]:
    return scene_lights(setup.scene, getattr(setup, "source", "<Scene>"))


def _trace(setup, ray, steps, want_surface=True, want_inscatter=True, shadow_epsilon=0.0,
           halo_radius=None, lights=None, shadows=True):
    """In-scatter and surface radiance (lists of 3 Float64 arrays) of the rays ``ray``: the
    sums over ``lights`` (default: every emitter of ``setup.scene``, ``scene_lights``).

    ``halo_radius`` (per ray, radians; None: point samples): a ray that passes within it of
    a light stands for its whole sample cell, approximated by a disk of that radius, so its
    halo factor ``1 / sin(beta)`` takes the disk average ``2 / radius``.

    Fog bounded by a null shape (``fog_bounds``): rays are traced in the scene of the other
    shapes, the in-scatter is integrated over the inside part of each camera ray only and
    every path is attenuated over its inside parts only. ``shadows=False``: no light path is
    occluded (the camera rays still end at their first surface). ``setup``: see
    ``oracle_setup``."""
    setup = oracle_setup(setup)
    source = setup.source
    bounds = fog_bounds(setup.scene, source)
    scene, med = ((setup.scene, setup.medium) if bounds is None
                  else (bounds.occluders, bounds.medium))
    lights = _lights_of(setup) if lights is None else lights
    _check_sun(lights, bounds, med, source)
    F64 = mi.Float64
    sig_t = [float(v) for v in med.sigma_t] if med is not None else [0.0, 0.0, 0.0]
    sig_s = [float(v) for v in med.sigma_s] if med is not None else [0.0, 0.0, 0.0]

    si = scene.ray_intersect(ray)
    hit = si.is_valid()
    occluders = scene if shadows else _empty_scene()
    t_max = F64(dr.select(hit, si.t, ray.maxt))
    cam = None                  # bounded fog: the inside interval of each camera ray
    if bounds is not None:
        t_in, t_out = _segment_inside(bounds.shell, ray.o, dr.normalize(ray.d), t_max)
        cam = (bounds.shell, t_in, t_out)
    surface = [F64(0.0)] * 3
    inscatter = [F64(0.0)] * 3
    in_fog = med is not None and any(s > 0 for s in sig_s)
    for light in lights:
        if want_surface:
            s = _surface_one(occluders, ray, si, hit, light, sig_t, shadow_epsilon, cam)
            surface = [a + b for a, b in zip(surface, s)]
        if want_inscatter and in_fog and light.kind == "directional":
            s = _inscatter_sun(occluders, ray, light, steps, sig_t, sig_s, med.g,
                               shadow_epsilon, cam)
            inscatter = [a + b for a, b in zip(inscatter, s)]
        elif want_inscatter and in_fog:
            s = _inscatter_one(occluders, ray, t_max, light, steps, sig_t, sig_s, med.g,
                               shadow_epsilon, halo_radius, cam)
            inscatter = [a + b for a, b in zip(inscatter, s)]
    return inscatter, surface


_EMPTY: list = []


def _empty_scene():
    """A scene without shapes (nothing occludes), made once."""
    if not _EMPTY:
        _EMPTY.append(mi.load_dict({"type": "scene"}))
    return _EMPTY[0]


def _surface_one(scene, ray, si, hit, light, sig_t, shadow_epsilon, cam=None):
    """``exp(-sigma_t (t_s + d (1 - eps))) f_r cos spec V`` of one light at the first hits
    (``cam = (shell, t_in, t_out)``: only the inside parts of both segments attenuate). The
    sun's shadow ray goes where volpath's does, to Mitsuba's far point ``ds.p`` at
    ``ds.dist = 2 max(R, |x - c|)``, beyond every shape."""
    F64, V3d = mi.Float64, mi.Vector3d
    if light.kind == "directional":
        ds, _ = light.emitter.sample_direction(si, mi.Point2f(0.5, 0.5), hit)
        target, wo, dist = ds.p, V3d(ds.d), F64(ds.dist)
    else:
        target = mi.Point3f(*[float(v) for v in light.position])
        to_l = V3d(*[float(v) for v in light.position]) - V3d(si.p)
        dist = dr.norm(to_l)
        wo = to_l / dist
    vis = hit & ~scene.ray_test(si.spawn_ray_to(target), hit)
    _, spec = light.emitter.sample_direction(si, mi.Point2f(0.5, 0.5), vis)
    f = si.bsdf(ray).eval(mi.BSDFContext(), si, si.to_local(mi.Vector3f(wo)), vis)
    if cam is None:
        tau_s = F64(si.t) + dist * (1.0 - shadow_epsilon)
    else:
        shell, t_in, t_out = cam
        a, b = _segment_inside(shell, si.p, mi.Vector3f(wo), dist * (1.0 - shadow_epsilon))
        tau_s = (t_out - t_in) + (b - a)      # t_out <= t_s: the camera ray's inside part
    return [dr.select(vis, F64(f[c]) * F64(spec[c]) * dr.exp(-sig_t[c] * tau_s), 0.0)
            for c in range(3)]


def _step(j, acc, k, d2, spec, sig_t, tau):
    """One quadrature point: ``(j + 1, acc_c + k d2 spec_c exp(-sigma_t,c tau))`` per channel
    (one exponential for a grey fog)."""
    F64 = mi.Float64
    if sig_t[0] == sig_t[1] == sig_t[2]:
        e = k * dr.exp(-sig_t[0] * tau) * d2
        return (j + 1, *(a + e * F64(spec[c]) for c, a in enumerate(acc)))
    return (j + 1, *(a + k * d2 * F64(spec[c]) * dr.exp(-sig_t[c] * tau)
                     for c, a in enumerate(acc)))


def _inscatter_one(scene, ray, t_max, light, steps, sig_t, sig_s, g, shadow_epsilon,
                   halo_radius, cam=None):
    """Midpoint quadrature in the angle ``gamma`` at ``light`` (module docstring); with
    ``cam = (shell, t_in, t_out)`` over ``[gamma(t_in), gamma(t_out)]`` only, the camera
    segment attenuated over ``t - t_in`` and the light segment over its inside part."""
    F64, V3d = mi.Float64, mi.Vector3d
    Lp = [float(v) for v in light.position]
    L64 = V3d(*Lp)
    Lf = mi.Point3f(*Lp)
    o = V3d(ray.o)
    w = dr.normalize(V3d(ray.d))
    ol = L64 - o
    D = dr.norm(ol)
    a = ol / D
    cos_b = dr.dot(w, a)
    sin_b = dr.norm(dr.cross(w, a))
    beta = dr.atan2(sin_b, cos_b)
    sin_b = dr.maximum(sin_b, SIN_BETA_MIN)
    if cam is None:
        gamma_0 = F64(0.0)
        gamma_max = dr.atan2(t_max * sin_b, D - t_max * cos_b)
    else:
        shell, t_in, t_out = cam
        gamma_0 = dr.atan2(t_in * sin_b, D - t_in * cos_b)
        gamma_max = dr.atan2(t_out * sin_b, D - t_out * cos_b)
    n_steps = dr.opaque(mi.UInt32, steps)
    dg = (gamma_max - gamma_0) / F64(n_steps)
    ray_time, ray_wav = ray.time, ray.wavelengths

    def body(j, a0, a1, a2):
        gam = gamma_0 + (F64(j) + 0.5) * dg
        s_g, c_g = dr.sin(gam), dr.cos(gam)
        s_bg = sin_b * c_g + cos_b * s_g        # sin(beta + gamma) from the clamped sin(beta):
        t = D * s_g / s_bg                      # stays > 0 at beta = pi (ray away from L)
        x = o + w * t
        d_l = D * sin_b / s_bg
        xf = mi.Point3f(x)
        to_l = Lf - xf
        df = dr.norm(to_l)
        vis = ~scene.ray_test(mi.Ray3f(xf, mi.Vector3f(to_l / df), df * (1.0 - SHADOW_SHORTEN),
                                         ray_time, ray_wav))
        # Mitsuba's emitted value at x (falloff, texture, 1/d^2); times d^2: the "I w" of
        # docs/design.md §2, whose 1/d^2 the change of variable t -> gamma has already absorbed
        ds, spec = emitted(light, xf, ray_time, ray_wav, vis)
        d2 = dr.square(F64(ds.dist))
        k = dr.select(vis, hg_phase(cos_b * c_g - sin_b * s_g, g), 0.0)
        if cam is None:
            tau = t + d_l * (1.0 - shadow_epsilon)
        else:                                   # inside parts only
            a, b = _segment_inside(shell, xf, ds.d, F64(ds.dist) * (1.0 - shadow_epsilon))
            tau = (t - t_in) + (b - a)
        return _step(j, (a0, a1, a2), k, d2, spec, sig_t, tau)

    zero = dr.zeros(F64, dr.width(D))
    state = (dr.zeros(mi.UInt32, dr.width(D)), zero, F64(zero), F64(zero))
    _, a0, a1, a2 = dr.while_loop(state, lambda j, *_: j < n_steps, body,
                                  label="oracle_inscatter")
    halo = 1.0 / sin_b
    if halo_radius is not None:
        halo = dr.select(beta < halo_radius, 2.0 / halo_radius, halo)
    scale = dg * halo / D
    return [acc * sig_s[c] * scale for c, acc in enumerate((a0, a1, a2))]


def _inscatter_sun(scene, ray, light, steps, sig_t, sig_s, g, shadow_epsilon, cam):
    """Midpoint quadrature in ``t`` with ``steps`` points over the inside part
    ``[t_in, t_out]`` of each camera ray (``cam = (shell, t_in, t_out)``) of a directional
    light (module docstring): ``sigma_s rho(theta) E V(x) exp(-sigma_t ((t - t_in) + l(x)))``,
    ``cos(theta) = w . a`` constant along the ray, ``l(x)`` the inside length of the sun ray
    from ``x`` (towards Mitsuba's far point, ``ds.d``, over ``ds.dist (1 - eps)``). The
    integrand is bounded (no light position to crowd the points around)."""
    F64, V3d = mi.Float64, mi.Vector3d
    shell, t_in, t_out = cam
    o = V3d(ray.o)
    w = dr.normalize(V3d(ray.d))
    n_steps = dr.opaque(mi.UInt32, steps)
    dt = (t_out - t_in) / F64(n_steps)
    ray_time, ray_wav = ray.time, ray.wavelengths

    def body(j, a0, a1, a2):
        t = t_in + (F64(j) + 0.5) * dt
        xf = mi.Point3f(o + w * t)
        ds, spec = emitted(light, xf, ray_time, ray_wav)
        vis = ~scene.ray_test(mi.Ray3f(xf, ds.d, ds.dist * (1.0 - SHADOW_SHORTEN), ray_time,
                                       ray_wav))
        a, b = _segment_inside(shell, xf, ds.d, F64(ds.dist) * (1.0 - shadow_epsilon))
        tau = (t - t_in) + (b - a)
        k = dr.select(vis, hg_phase(dr.dot(w, V3d(ds.d)), g), 0.0)
        return _step(j, (a0, a1, a2), k, 1.0, spec, sig_t, tau)

    zero = dr.zeros(F64, dr.width(t_in))
    state = (dr.zeros(mi.UInt32, dr.width(t_in)), zero, F64(zero), F64(zero))
    _, a0, a1, a2 = dr.while_loop(state, lambda j, *_: j < n_steps, body,
                                  label="oracle_inscatter_sun")
    return [acc * sig_s[c] * dt for c, acc in enumerate((a0, a1, a2))]


def render_oracle(setup, steps: int = DEFAULT_STEPS, subpixels: int = 1,
                  surface_subpixels: int | None = None, refine: int = 1,
                  refine_tol: float = REFINE_TOL, shadow_epsilon: float | None = None,
                  progress: bool = False, max_lanes: int = MAX_LANES,
                  halo: str = "point", shadows: bool = True) -> OracleImages:
    """Oracle images of ``setup``.

    ``subpixels = n``: the in-scatter of a pixel is the average over an ``n x n`` grid of
    cell-centre rays (1: pixel centres); the surface term uses ``surface_subpixels`` (default
    ``n``; it costs two rays per sample, so a finer grid is cheap). ``refine = r > 1``: a pixel
    whose sub-sample values of one term deviate from their least-squares plane over the pixel
    (which the grid average integrates exactly), or whose neighbour the planes do not predict,
    by more than ``refine_tol`` times the pixel's value (see ``refine_flags``) -- an edge, a
    shadow boundary, the light's halo -- is recomputed for that term with the Fibonacci
    lattice of about ``(n r)^2`` points (``lattice_offsets``, ``fibonacci_nearest``: rows and
    columns resolved to ``1 / N`` instead of ``1 / (n r)``, so that an edge along a pixel row,
    common in these scenes, is not missed between grid rows). Deterministic.
    ``halo = "cell"`` (sub-pixel renders): the sample whose ray passes within its cell's radius
    of the light carries the cell average of the light's ``1 / beta`` halo instead of its point
    value, which is unbounded (``_trace``); "point": every sample is a point value.
    ``shadows=False``: no light path is occluded (the unshadowed scale of ``validation.stress``).
    """
    if halo not in ("point", "cell"):
        raise ValueError(f"halo must be 'point' or 'cell', got {halo!r}")
    setup = oracle_setup(setup)
    n_surf = subpixels if surface_subpixels is None else surface_subpixels
    for name, val in (("steps", steps), ("subpixels", subpixels), ("refine", refine),
                      ("surface_subpixels", n_surf)):
        if int(val) != val or val < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {val}")
    if refine > 1 and min(subpixels, n_surf) < 2:
        raise ValueError("refine needs a sub-pixel grid of at least 2 x 2 to judge a pixel")
    eps = mitsuba_shadow_epsilon() if shadow_epsilon is None else float(shadow_epsilon)
    W, H = setup.camera.width, setup.camera.height
    pixels = np.arange(W * H)
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(desc="oracle rays", unit="ray", unit_scale=True, total=0)
    images, refined = {}, {}
    for term, n in (("surface", n_surf), ("inscatter", subpixels)):
        img, resid, slope = _average(setup, steps, eps, pixels, subpixel_offsets(n), term,
                                     bar, max_lanes, halo_cells=halo == "cell", shadows=shadows)
        refined[term] = 0
        if refine > 1:
            flag = refine_flags(img.reshape(H, W, 3), resid.reshape(H, W, 3),
                                slope.reshape(H, W, 2, 3), refine_tol).ravel()
            sel = pixels[flag]
            refined[term] = int(sel.size)
            if sel.size:
                offs = lattice_offsets(fibonacci_nearest((n * refine) ** 2))
                img[sel] = _average(setup, steps, eps, sel, offs, term, bar, max_lanes,
                                    want_residual=False, halo_cells=halo == "cell",
                                    shadows=shadows)[0]
        images[term] = img.reshape(H, W, 3)
    if bar is not None:
        bar.close()
    ins, srf = images["inscatter"], images["surface"]
    return OracleImages(full=(ins + srf).astype(np.float32), inscatter=ins.astype(np.float32),
                        surface=srf.astype(np.float32), steps=steps, subpixels=subpixels,
                        surface_subpixels=n_surf, refine=refine, refine_tol=refine_tol,
                        shadow_epsilon=eps,
                        refined_pixels=refined, seconds=time.perf_counter() - t0)


def refine_flags(img, resid, slope, tol):
    """HxW bool: pixels the sub-pixel grid may have integrated badly.

    ``img`` HxWx3 pixel means, ``resid`` HxWx3 largest deviation of a pixel's sub-samples from
    their least-squares plane, ``slope`` HxWx2x3 that plane's x and y gradients (per pixel).
    A pixel is flagged when (a) ``resid > tol * max(value, floor)`` (an edge or a strong
    curvature inside the pixel) or (b) the planes of two 4-neighbours, extrapolated by one
    pixel, both miss the other pixel's value by more than that (an edge that passes between
    the sub-samples near the common border, invisible inside either pixel: both are flagged).
    ``floor = 1e-3`` times the 99th percentile of ``img``.
    """
    floor = 1e-3 * float(np.percentile(img, 99))
    thr = tol * np.maximum(img, floor)
    flag = np.any(resid > thr, axis=-1)
    for axis in (1, 0):                                # x neighbours, then y neighbours
        sl = slope[..., 0 if axis == 1 else 1, :]
        lo = [slice(None)] * 2
        hi = [slice(None)] * 2
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        lo, hi = tuple(lo), tuple(hi)
        t = np.maximum(thr[lo], thr[hi])
        bad = np.any((np.abs(img[hi] - img[lo] - sl[lo]) > t)
                     & (np.abs(img[lo] - img[hi] + sl[hi]) > t), axis=-1)
        flag[lo] |= bad
        flag[hi] |= bad
    return flag


def _average(setup, steps, eps, pixels, offsets, term, bar, max_lanes, want_residual=True,
             halo_cells=False, shadows=True):
    """Mean over the sub-pixel points ``offsets`` of one term ("surface" or "inscatter") for the
    flat pixel indices ``pixels``, the largest deviation of the sub-samples from their
    least-squares plane (the midpoint rule's blind spot), each (len(pixels), 3), and that
    plane's x and y slopes per pixel, (len(pixels), 2, 3); float64."""
    offs = np.asarray(offsets, dtype=np.float64)
    n_sub = len(offs)
    X = np.column_stack([np.ones(n_sub), offs - 0.5])     # planes over the pixel
    X_pinv = np.linalg.pinv(X)
    k = len(pixels)
    mean, resid, slope = np.zeros((k, 3)), np.zeros((k, 3)), np.zeros((k, 2, 3))
    per = max(1, max_lanes // n_sub)  # pixels per launch; lanes are (pixel, sub-sample) pairs
    for p0 in range(0, k, per):
        pix = pixels[p0:p0 + per]
        m = len(pix)
        lane_off = np.tile(offs, (m, 1))
        ray = camera_rays(setup, np.repeat(pix, n_sub), lane_off[:, 0], lane_off[:, 1])
        radius = None
        if halo_cells and n_sub > 1:             # cell of n_sub samples in a pixel, as a disk
            cam = setup.camera
            side = 2 * math.tan(math.radians(cam.fov_x) / 2) / cam.width   # at the film centre
            fwd = mi.Vector3f(*(float(v) for v in cam.to_world[:3, 2]))
            cz = dr.dot(dr.normalize(ray.d), fwd)
            radius = mi.Float64(side * dr.square(cz) / math.sqrt(math.pi * n_sub))
        ins, srf = _trace(setup, ray, steps, term == "surface", term == "inscatter", eps, radius,
                          shadows=shadows)
        res = srf if term == "surface" else ins
        dr.eval(res)
        vals = np.stack([_np(c, m * n_sub) for c in res], -1).reshape(m, n_sub, 3)
        mean[p0:p0 + m] = vals.mean(1)
        if want_residual and n_sub > 3:
            coef = np.matmul(X_pinv, vals)                  # (m, 3 coefficients, 3 channels)
            resid[p0:p0 + m] = np.abs(vals - np.matmul(X, coef)).max(1)
            slope[p0:p0 + m] = coef[:, 1:]
        if bar is not None:
            bar.total += m * n_sub
            bar.update(m * n_sub)
    return mean, resid, slope


def _np(x, count):
    a = np.asarray(x.numpy(), dtype=np.float64)
    return np.broadcast_to(a, (count,)) if a.size == 1 else a


# ------------------------------------------------------------------------------------------------
# Brute force (numpy, no visibility) for the tests
# ------------------------------------------------------------------------------------------------

def inscatter_brute_force(origin, direction, t_max, light_pos, intensity, sigma_t, sigma_s,
                          g=0.0, falloff=None, n=200_000):
    """In-scatter of one ray by a fine composite Gauss-Legendre quadrature *in t* (numpy).

    ``L = Integral_0^t_max sigma_s I w(x) rho / |x - L|^2 exp(-sigma_t (t + |x - L|)) dt`` with
    ``x = o + t w``, no occlusion. The panels are graded geometrically around the point of
    closest approach to the light (the peak of the integrand). ``falloff(cos_axis)`` is the spot
    weight of the unit direction from the light to ``x`` given as a function of that direction
    (``None`` for a point light). Returns RGB (3,) float64.
    """
    o = np.asarray(origin, np.float64)
    w = np.asarray(direction, np.float64)
    w = w / np.linalg.norm(w)
    Lp = np.asarray(light_pos, np.float64)
    sig_t = np.broadcast_to(np.asarray(sigma_t, np.float64), (3,))
    sig_s = np.broadcast_to(np.asarray(sigma_s, np.float64), (3,))
    I = np.broadcast_to(np.asarray(intensity, np.float64), (3,))
    tc = float(np.clip(np.dot(Lp - o, w), 0.0, t_max))
    b = max(float(np.linalg.norm(Lp - (o + tc * w))), 1e-12)
    if not np.isfinite(t_max):
        t_max = tc + b + 60.0 / max(float(sig_t.min()), 1e-300)
    # breakpoints: tc +- b * 2^k, clipped to [0, t_max]
    ks = b * 2.0 ** np.arange(-6, 60)
    pts = np.concatenate([[0.0, t_max, tc], tc - ks, tc + ks])
    pts = np.unique(np.clip(pts, 0.0, t_max))
    per = max(8, n // max(len(pts) - 1, 1))
    xg, wg = np.polynomial.legendre.leggauss(min(per, 200))
    reps = max(1, per // len(xg))
    total = np.zeros(3)
    for lo, hi in zip(pts[:-1], pts[1:]):
        if hi <= lo:
            continue
        sub = np.linspace(lo, hi, reps + 1)
        for s0, s1 in zip(sub[:-1], sub[1:]):
            t = 0.5 * (s1 - s0) * xg + 0.5 * (s1 + s0)
            x = o + t[:, None] * w
            v = Lp - x
            d = np.linalg.norm(v, axis=1)
            cos_th = (v @ w) / d
            f = hg_phase(cos_th, g) / d ** 2
            if falloff is not None:
                f = f * falloff(-v / d[:, None])
            att = np.exp(-np.outer(t + d, sig_t))
            total += 0.5 * (s1 - s0) * ((wg * f) @ att)
    return sig_s * I * total


# ------------------------------------------------------------------------------------------------
# Command line
# ------------------------------------------------------------------------------------------------

def main(argv=None) -> int:
    """``python -m validation.oracle SCENE.xml --out DIR [...]``: oracle EXRs + JSON."""
    import argparse
    import json
    import os
    import sys

    from epi_scatter.exr import write_exr

    ap = argparse.ArgumentParser(prog="python -m validation.oracle",
                                 description="Deterministic single-scattering oracle images.")
    ap.add_argument("scene", help="Mitsuba scene XML")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--steps", type=int, default=DEFAULT_STEPS)
    ap.add_argument("--subpixels", type=int, default=1, help="n: n x n rays per pixel")
    ap.add_argument("--surface-subpixels", type=int, help="grid of the surface term")
    ap.add_argument("--refine", type=int, default=1, help="finer grid factor at edges")
    ap.add_argument("--physical", action="store_true",
                    help="no Mitsuba shadow epsilon (exact exp(-sigma_t d))")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--compare-to", metavar="DIR",
                    help="after rendering, print the differences to the oracle EXRs of the "
                         "same scene in DIR (e.g. rendered by another version)")
    args = ap.parse_args(argv)
    try:
        setup = load_setup(args.scene, res=args.res)
        img = render_oracle(setup, args.steps, args.subpixels, args.surface_subpixels,
                            args.refine, shadow_epsilon=0.0 if args.physical else None,
                            progress=not args.quiet)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stem = os.path.splitext(os.path.basename(args.scene))[0]
    os.makedirs(args.out, exist_ok=True)
    meta = {k: getattr(img, k) for k in ("steps", "subpixels", "surface_subpixels", "refine",
                                         "refine_tol", "shadow_epsilon", "refined_pixels",
                                         "seconds")}
    for term in ("full", "inscatter"):
        write_exr(os.path.join(args.out, f"{stem}_oracle_{term}.exr"), getattr(img, term),
                  stem=stem, quantity=f"oracle {term}")
    with open(os.path.join(args.out, f"{stem}_oracle.json"), "w") as f:
        json.dump(dict(meta, scene=os.path.basename(args.scene), resolution=[args.res] * 2), f,
                  indent=2)
    print(f"{stem}: oracle in {img.seconds:.1f} s")
    if args.compare_to:
        from epi_scatter.exr import read_exr
        for term in ("full", "inscatter"):
            other = read_exr(os.path.join(args.compare_to, f"{stem}_oracle_{term}.exr"))
            d = image_difference(other, getattr(img, term))
            print(f"{stem} {term} vs {args.compare_to}: " + ", ".join(
                f"{k} {v:.3g}" for k, v in d.items()))
    return 0


def image_difference(ref, test) -> dict:
    """Largest relative difference of ``test`` to ``ref`` over the elements above 1e-3 of
    ref's 99th percentile, largest absolute difference over that percentile, and the number of
    elements that are zero in one image only."""
    ref, test = np.asarray(ref, np.float64), np.asarray(test, np.float64)
    p99 = float(np.percentile(ref, 99))
    m = ref > 1e-3 * p99
    return {"max_rel": float(np.max(np.abs(test[m] / ref[m] - 1))) if np.any(m) else 0.0,
            "max_abs_over_p99": float(np.max(np.abs(test - ref))) / p99 if p99 > 0 else 0.0,
            "zero_mismatch": int(np.count_nonzero((ref == 0) != (test == 0)))}


if __name__ == "__main__":
    import sys
    sys.exit(main())
