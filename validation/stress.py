"""Stress cases (issue 6): random placements, media and settings, each rendered and checked.

Five families of cases share the checks, records and summaries. The point family (``Case``):
one point light in fog filling the scene. A case is a point of the unit cube
``[0, 1]^N_UNIT`` plus a light placement (``PLACEMENTS``); ``case_from_unit`` maps it to a
scene and settings, so that the random long mode (numpy) and the property-based tests
(hypothesis, which likes the cube's corners: sigma_t = 0, g = +-0.99, 1 slice, 2 gamma
samples, 1x1 images) draw from the same space. The lamps family (``LampCase``,
``lamp_case_from_unit``): 1 to 3 point, spot (plain, checkerboard, grey or colour bitmap) and
projector (uniform or bitmap) lights, the fog filling the scene or inside a null-boundary
cube or sphere with the camera and the lights inside, outside or within 1e-3 of its
boundary, default settings but for 1 case in 5. The sun family (``sun_case_from_unit``): a
directional light among them. The defaults family (``default_case_from_unit``): the point
family's scenes at ``Settings()``, bound: the README's promise; the blended family
(``random_blended_case``) the same scenes with the slices' edges blended
(``resolve_edges=False``). ``check_case`` renders a case and checks:
the image is finite and >= 0, every tree walk ended within its bound (``2 n`` nodes, n the
gamma samples used), and the in-scatter relMSE against the oracle (physical light paths,
``shadow_epsilon = 0``), floored at the unshadowed scale (``floored_relmse``, ``unshadowed``),
is within ``error_bound(case)``; the lights' parts
sum to the in-scatter, a skipped light's part is 0 and a light that cannot reach a visible
point is skipped with its reason; a case the renderer refuses by design (``refusal``) must
raise that ``SceneError``, counted as a refusal. Each case records its render's warnings
(``Result.warnings``): a case over its bound fails only when its render does not warn
(``verdict``: within, over and warned, over and silent, warned within a looser class bound,
warned but within the bound and the promise = a false alarm).
``run`` checks many cases of a family and ``write_summary`` records them (JSON + Markdown)
under ``reports/``.
"""
from __future__ import annotations

import json
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass, replace

import numpy as np

CAMERA = (0.0, 0.0, 6.0)        # looks at the origin, +y up, fov 50 degrees
FOV = 50.0
PLACEMENTS = ("frustum", "behind", "axis_front", "axis_behind", "close", "far")
N_UNIT = 13                     # unit-cube coordinates per case
MAX_SAMPLES = 1 << 21           # slices x gamma samples per case (rendering cost cap)
CORE = 1e-5                     # rays within this angle of the light or its antipode: no oracle
SIGMA_T_D_MAX = 50.0
G_MAX = 0.99


@dataclass(frozen=True)
class Case:
    """One stress case (world units, radians)."""
    placement: str
    light: tuple
    sigma_t: float
    albedo: float
    g: float
    slices: int
    gamma_samples: int
    rank: int
    width: int
    height: int
    occluder: bool
    rectification: str
    defaults: bool = False      # rendered with ``Settings()`` (the defaults family)
    blended: bool = False       # ... with ``resolve_edges=False`` (the blended family)

    @property
    def distance(self) -> float:
        return float(np.linalg.norm(np.subtract(self.light, CAMERA)))


def _direction(cone: float, u1: float, u2: float, axis=(0.0, 0.0, -1.0)) -> np.ndarray:
    """Unit vector within ``cone`` radians of ``axis`` (+-z), uniform in (cos, azimuth)."""
    c = 1.0 - u1 * (1.0 - math.cos(cone))
    s = math.sqrt(max(0.0, 1.0 - c * c))
    phi = 2.0 * math.pi * u2
    return np.array([s * math.cos(phi), s * math.sin(phi), c * axis[2]])


def case_from_unit(placement: str, u, max_samples: int = MAX_SAMPLES) -> Case:
    """The case at unit coordinates ``u`` (N_UNIT floats in [0, 1]) for ``placement``:

    light: ``frustum`` within 20 deg of the view axis at 0.5..10; ``behind`` within 20 deg of
    the axis behind the camera at 0.5..10; ``axis_front`` / ``axis_behind`` exactly on it;
    ``close`` 10^-4.5 .. 10^-1 from the camera in any direction (below 1e-4 the camera is at
    the light); ``far`` 10^3 .. 10^5 away. Medium: sigma_t D in [0, 50] (0 below u = 0.05),
    albedo in [0, 1], g in [-0.99, 0.99]. Settings: slices 1..4096 (log), gamma samples
    2..8192 (powers of two), rank 1..16, image 1..16 x 1..16, an occluder (sphere) or not,
    rectification trace or resample (1/4). Slices are reduced until slices x gamma samples
    <= ``max_samples`` (cost).
    """
    u = [min(1.0, max(0.0, float(x))) for x in u]
    if placement not in PLACEMENTS:
        raise ValueError(f"placement {placement!r}: supported: {', '.join(PLACEMENTS)}")
    cam = np.array(CAMERA)
    dist = 0.5 + 9.5 * u[0]
    if placement == "frustum":
        light = cam + dist * _direction(math.radians(20), u[1], u[2])
    elif placement == "behind":
        light = cam + dist * _direction(math.radians(20), u[1], u[2], (0.0, 0.0, 1.0))
    elif placement == "axis_front":
        light = cam + np.array([0.0, 0.0, -dist])
    elif placement == "axis_behind":
        light = cam + np.array([0.0, 0.0, dist])
    elif placement == "close":
        light = cam + 10 ** (-4.5 + 3.5 * u[0]) * _direction(math.pi, u[1], u[2])
    else:
        light = cam + 10 ** (3 + 2 * u[0]) * _direction(math.pi, u[1], u[2])
    D = float(np.linalg.norm(light - cam))
    slices, gamma, rank, rectification = _settings_from_unit(u[6], u[7], u[8], u[12], max_samples)
    return Case(placement, tuple(float(x) for x in light), _tau(u[3]) / D, u[4], _g(u[5]),
                slices, gamma, rank, 1 + min(15, int(16 * u[9])), 1 + min(15, int(16 * u[10])),
                u[11] >= 0.5, rectification)


def _tau(u: float) -> float:
    """sigma_t D in [0, SIGMA_T_D_MAX] (0 below u = 0.05)."""
    return 0.0 if u < 0.05 else SIGMA_T_D_MAX * (u - 0.05) / 0.95


def _g(u: float) -> float:
    return G_MAX * (2 * u - 1)


def _settings_from_unit(u_slices, u_gamma, u_rank, u_rect, max_samples):
    """(slices, gamma samples, rank, rectification) of ``case_from_unit``."""
    gamma = 1 << (1 + round(12 * u_gamma))
    slices = max(1, round(4096 ** u_slices))
    while slices > 1 and slices * gamma > max_samples:
        slices //= 2
    return slices, gamma, 1 + min(15, int(16 * u_rank)), "resample" if u_rect >= 0.75 else "trace"


def random_case(rng: np.random.Generator) -> Case:
    """A uniformly drawn case."""
    return case_from_unit(PLACEMENTS[rng.integers(len(PLACEMENTS))], rng.random(N_UNIT))


DEFAULT_SIZES = (8, 32)         # the defaults family's image sides (pixels)


def default_case_from_unit(placement: str, u) -> Case:
    """The defaults-family case at ``u`` (N_UNIT floats): the scene of ``case_from_unit``
    (placement, light, medium, occluder), an image of DEFAULT_SIZES a side (``u[9]``,
    ``u[10]``), rendered with ``Settings()``: none of the drawn slices, gamma samples, rank,
    rectification or map size (``settings_of``)."""
    c = case_from_unit(placement, u)
    lo, hi = DEFAULT_SIZES
    side = [lo + min(hi - lo, int((hi - lo + 1) * min(1.0, max(0.0, float(x)))))
            for x in (u[9], u[10])]
    return replace(c, slices=None, gamma_samples=1024, rank=4, rectification="trace",
                   width=side[0], height=side[1], defaults=True)


def random_default_case(rng: np.random.Generator) -> Case:
    """A uniformly drawn defaults-family case."""
    return default_case_from_unit(PLACEMENTS[rng.integers(len(PLACEMENTS))], rng.random(N_UNIT))


BLENDED_SIZES = (32, 96)        # the blended family's image sides (pixels)


def random_blended_case(rng: np.random.Generator) -> Case:
    """A defaults-family scene, BLENDED_SIZES pixels a side (edges cross more of its rays than
    of the defaults family's), rendered with the slices' edges blended, not traced
    (``Settings(resolve_edges=False)``): its visibility check must warn where the blend is
    off by more than the promise."""
    c = random_default_case(rng)
    lo, hi = DEFAULT_SIZES
    grow = lambda side: BLENDED_SIZES[0] + (side - lo) * (BLENDED_SIZES[1] - BLENDED_SIZES[0]) \
        // (hi - lo)   # noqa: E731
    return replace(c, width=grow(c.width), height=grow(c.height), blended=True)


def scene_of(case) -> dict:
    """The case's Mitsuba scene dict: camera in the medium, the point light, a floor at y = -1
    and (``occluder``) a sphere between them (a ``LampCase``: ``_lamp_scene``)."""
    if isinstance(case, LampCase):
        return _lamp_scene(case)
    d = _scene(CAMERA, (0, 0, 0), case.width, case.height, case.occluder,
               {"type": "homogeneous", "sigma_t": case.sigma_t, "albedo": case.albedo,
                "phase": {"type": "hg", "g": case.g}})
    d["light"] = {"type": "point", "position": list(case.light),
                  "intensity": {"type": "rgb", "value": [10.0] * 3}}
    return d


def _scene(origin, target, width, height, occluder, medium) -> dict:
    """Camera (``medium``: the sensor's, or None) looking at ``target``, a floor at y = -1
    and (``occluder``) the ball."""
    import mitsuba as mi
    diffuse = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.6, 0.6, 0.6]}}
    T = mi.ScalarTransform4f()
    cam = {"type": "perspective", "fov": FOV,
           "to_world": T.look_at(origin=list(origin), target=list(target), up=[0, 1, 0]),
           "film": {"type": "hdrfilm", "width": width, "height": height,
                    "rfilter": {"type": "box"}}}
    if medium is not None:
        cam["medium"] = medium
    d = {"type": "scene", "camera": cam,
         "floor": {"type": "rectangle", "bsdf": diffuse,
                   "to_world": T.translate([0, -1, 0]).rotate([1, 0, 0], -90).scale(5.0)}}
    if occluder:
        d["ball"] = {"type": "sphere", "center": [0.3, 0.2, 0.5], "radius": 0.4, "bsdf": diffuse}
    return d


def settings_of(case: Case):
    """The case's settings: ``Settings()`` for the defaults family, else the drawn ones (the
    resample mode's shadow map at 64^2)."""
    from epi_scatter.pipeline import Settings
    if getattr(case, "defaults", False):
        return Settings(resolve_edges=not case.blended)
    return Settings(slices=case.slices, gamma_samples=case.gamma_samples, rank=case.rank,
                    rectification=case.rectification, shadow_map_size=64)


# ------------------------------------------------------------------------------------------
# The lamps family: several lights of every kind, textures, fog bounded by a shape
# ------------------------------------------------------------------------------------------
FOGS = ("scene", "cube", "sphere")
LAMP_KINDS = (("point", None), ("point", None), ("spot", None), ("spot", "checker"),
              ("spot", "grey"), ("spot", "colour"), ("projector", None),
              ("projector", "grey"), ("projector", "colour"))     # (kind, texture), by weight
BOUNDARY = 1e-3                 # "on the boundary": within this of it (and >= 1e-5, see below)
MAX_LAMPS = 3
N_SCENE = 24                    # unit coordinates of the scene, then N_LAMP per lamp
N_LAMP = 11
N_LAMP_UNIT = N_SCENE + MAX_LAMPS * N_LAMP


@dataclass(frozen=True)
class Lamp:
    """One light of a ``LampCase`` (world units, degrees). ``texture``: spot: None,
    "checker" (random to_uv scale and colours), a small random "grey" or "colour" bitmap
    (nearest filter); projector: None (uniform), "grey" or "colour" bitmap; ``seed`` draws
    it. ``away``: a spot behind the camera facing away from everything it sees. A sun:
    ``target`` is its direction of travel, ``intensity`` its irradiance (W/m^2)."""
    kind: str                   # "point", "spot", "projector", "sun" (``target``: its direction)
    position: tuple
    target: tuple               # spot, projector: the axis points at it
    intensity: float            # point, spot: W/sr (grey); projector: scale
    angle: float                # spot: cutoff (beam width 0.7 x); projector: fov
    texture: str | None = None
    seed: int = 0
    away: bool = False
    aim: str | None = None      # the sun: how its direction was drawn (SUN_AIMS)


@dataclass(frozen=True)
class LampCase:
    """A stress case of the lamps family: 1 to MAX_LAMPS lamps; the fog filling the scene
    (the sensor's medium, ``fog="scene"``) or inside a null-boundary ``cube`` (rotated by
    ``rotation`` degrees about y) or ``sphere`` of half-size ``size`` at ``center``, vacuum
    outside; the floor and (``occluder``) the ball of ``Case``; settings as ``Case``'s, the
    defaults being ``Settings()``'s (``slices=None``: auto)."""
    lamps: tuple
    fog: str
    camera: tuple
    target: tuple
    center: tuple
    size: float
    rotation: float
    sigma_t: tuple              # RGB
    albedo: float
    g: float
    width: int
    height: int
    occluder: bool
    slices: int | None = None
    gamma_samples: int = 1024
    rank: int = 4
    rectification: str = "trace"

    @property
    def distance(self) -> float:
        """Camera to the farthest lamp (the sun: the volume's diameter)."""
        return max(float(np.linalg.norm(np.subtract(lp.position, self.camera)))
                   if lp.kind != "sun" else 2 * self.size for lp in self.lamps)

    def to_world(self) -> np.ndarray:
        """The fog volume's to_world (4 x 4): a unit cube or sphere moved, turned, scaled."""
        a = math.radians(self.rotation)
        m = np.diag([self.size, self.size, self.size, 1.0])
        m[:3, :3] = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0],
                              [-math.sin(a), 0, math.cos(a)]]) * self.size
        m[:3, 3] = self.center
        return m

    def margin(self, p) -> float:
        """Signed distance-like inside test of point ``p``: < 0 inside the volume (cube: the
        L-inf distance to its faces, sphere: to its surface), > 0 outside."""
        local = np.linalg.solve(self.to_world(), [*p, 1.0])[:3]
        return float((np.linalg.norm(local) if self.fog == "sphere"
                      else np.abs(local).max()) - 1.0) * self.size


def _unit_dir(u1, u2, max_elevation=90.0):
    """Unit vector of azimuth 2 pi u1 and elevation within +-max_elevation deg (u2)."""
    el = math.radians(max_elevation * (2 * u2 - 1))
    az = 2 * math.pi * u1
    return np.array([math.cos(el) * math.cos(az), math.sin(el), math.cos(el) * math.sin(az)])


def _volume_point(fog, u1, u2, u3):
    """(local point, local outward normal) on the unit cube or sphere's surface."""
    if fog == "sphere":
        n = _unit_dir(u1, u2)
        return n, n
    axis, side = int(3 * u1) % 3, 1.0 if u1 * 6 % 2 < 1 else -1.0
    p = np.array([2 * u2 - 1, 2 * u3 - 1, 0.0])
    p = np.insert(p[:2], axis, side)
    return p, np.eye(3)[axis] * side


def _place(m, fog, where, u1, u2, u3, u_off, nearest=-5):
    """A point ``where`` ("inside", "outside" 0.05 .. 3 off the boundary, "near": 10^nearest
    .. BOUNDARY off it, inside or outside (u_off), "on": on it) of the volume ``m`` (to_world)."""
    if where == "inside":
        local = (_unit_dir(u1, u2) * u3 ** (1 / 3) if fog == "sphere"
                 else 2 * np.array([u1, u2, u3]) - 1) * 0.9
        return m[:3, :3] @ local + m[:3, 3]
    p, n = _volume_point(fog, u1, u2, u3)
    off = {"outside": 0.05 + 3 * u_off, "on": 0.0,
           "near": math.copysign(BOUNDARY * 10 ** ((nearest + 3) * abs(2 * u_off - 1)),
                                 u_off - 0.5)}[where]
    world_n = m[:3, :3] @ n
    return m[:3, :3] @ p + m[:3, 3] + off * world_n / np.linalg.norm(world_n)


def lamp_case_from_unit(u, max_samples: int = MAX_SAMPLES) -> LampCase:
    """The lamps-family case at unit coordinates ``u`` (N_LAMP_UNIT floats in [0, 1]).

    Scene (N_SCENE coordinates). Fog: the scene's, a cube or a sphere (half-size 0.8 .. 1.6,
    its centre above the floor, the cube turned by 0 .. 90 deg about y). Camera: scene fog:
    x -1.5 .. 1.5, y 0.75 .. 2.25, z 4 .. 8, looking at the origin; volume: inside (0.4),
    outside (0.4: 1.8 .. 3.8 half-sizes from the centre, up to 36 deg above it), 1e-4 ..
    BOUNDARY off its surface on either side (0.16; the renderer's camera tolerance is 1e-5
    relative) or on it (0.04: a refusal). Medium: sigma_t D as ``Case``'s (D: the camera's
    distance to its target, or the volume's diameter), chromatic (0.3; 0.03 when a lamp is
    outside the volume: a refusal), albedo and g as ``Case``'s. Images 8 .. 24 px a side,
    the ball (1/2), the random settings of ``Case`` (1/5; else the defaults). Lamps: 1 .. 3
    of N_LAMP coordinates each: a (kind, texture) of LAMP_KINDS; scene fog: anywhere in
    x -3 .. 3, y -0.8 .. 3, z -3 .. 5; volume: inside (0.4), outside (0.3: 0.05 .. 3.05 off
    its surface) or 1e-5 .. BOUNDARY off it on either side (0.3); a spot facing away
    (``away``, 0.1, behind the camera), a zero intensity (0.08).
    """
    u = [min(1.0, max(0.0, float(x))) for x in u]
    fog = FOGS[min(2, int(3 * u[1]))]
    size, rotation = 0.8 + 0.8 * u[6], 90.0 * u[7] if fog == "cube" else 0.0
    center = np.array([0.6 * u[22] - 0.3, -0.5 + 1.8 * size, 0.6 * u[23] - 0.3])
    proto = LampCase((), fog, (0, 0, 0), (0, 0, 0), tuple(center), size, rotation, (0,) * 3,
                     0, 0, 1, 1, False)
    m = proto.to_world()
    if fog == "scene":
        cam = np.array([3 * u[3] - 1.5, 0.75 + 1.5 * u[4], 4 + 4 * u[5]])
        target, D = np.zeros(3), float(np.linalg.norm(cam))
    else:
        D = 2 * size
        where = ("inside" if u[2] < 0.4 else "outside" if u[2] < 0.8 else
                 "near" if u[2] < 0.96 else "on")
        if where == "outside":
            cam = center + size * (1.8 + 2 * u[5]) * _unit_dir(u[3], 0.5 + u[4] * 0.45, 40)
        else:
            cam = _place(m, fog, where, u[3], u[4], u[5], u[4], nearest=-4)
        target = (cam + _unit_dir(u[3] + 0.5, u[4], 30) if where == "inside"
                  else center + size * 0.3 * (2 * np.array(u[3:6]) - 1))
    chromatic = u[9] < 0.3
    lamps = []
    for k in range(1 + min(2, int(3 * u[0]))):
        v = u[N_SCENE + k * N_LAMP:N_SCENE + (k + 1) * N_LAMP]
        kind, texture = LAMP_KINDS[min(len(LAMP_KINDS) - 1, int(len(LAMP_KINDS) * v[0]))]
        away = kind == "spot" and v[1] < 0.1
        aim = center + size * (2 * np.array(v[5:8]) - 1)
        if away:
            back = -(target - cam) / np.linalg.norm(target - cam)
            pos = cam + back * (0.5 + v[2]) + 0.2 * (2 * np.array(v[2:5]) - 1)
            aim = pos + back + 0.3 * (2 * np.array(v[5:8]) - 1)      # within 28 deg of back
        elif fog == "scene":
            pos = np.array([6 * v[2] - 3, -0.8 + 3.8 * v[3], 8 * v[4] - 3])
        else:
            where = "inside" if v[1] < 0.4 else "outside" if v[1] < 0.7 else "near"
            pos = _place(m, fog, where, v[2], v[3], v[4], v[8])
        lamps.append(Lamp(kind, tuple(float(x) for x in pos), tuple(float(x) for x in aim),
                          0.0 if v[9] < 0.08 else (1 + 9 * v[9] if kind == "projector"
                                                   else 5 + 35 * v[9]),
                          15 + 45 * v[8] if kind == "projector" else 10 + 50 * v[8],
                          texture, int(v[10] * 2 ** 31), away))
    if fog != "scene" and any(proto.margin(lp.position) > 0 for lp in lamps):
        chromatic = u[9] < 0.03
    sigma = _tau(u[8]) / D * (np.array([1.0, 0.3 + 0.7 * u[10], 0.3 + 0.7 * u[11]])
                               if chromatic else np.ones(3))
    tuned = (_settings_from_unit(u[18], u[19], u[20], u[21], max_samples) if u[17] < 0.2
             else (None, 1024, 4, "trace"))
    return LampCase(tuple(lamps), fog, tuple(float(x) for x in cam),
                    tuple(float(x) for x in target), tuple(float(x) for x in center), size,
                    rotation, tuple(float(x) for x in sigma), u[12], _g(u[13]),
                    8 + min(16, int(17 * u[14])), 8 + min(16, int(17 * u[15])), u[16] >= 0.5,
                    *tuned)


SUN_AIMS = ("sky", "view axis", "behind", "grazing", "screen-parallel", "any")
N_SUN_UNIT = N_LAMP_UNIT + 5


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def sun_case_from_unit(u, max_samples: int = MAX_SAMPLES) -> LampCase:
    """The sun-family case at unit coordinates ``u`` (N_SUN_UNIT floats): the lamps case of
    ``u[:N_LAMP_UNIT]`` in a fog volume (cube or sphere), its first lamp replaced by a sun of
    irradiance 1 .. 10 whose direction ``u[N_LAMP_UNIT:]`` aims (SUN_AIMS, equally likely):
    from the sky (elevation 5 .. 85 deg), along the view axis from in front (the epipole at
    the image centre) or from behind the camera (the anti-epipole there), grazing a face of
    the cube (within 1e-3 rad of its plane; a sphere: from the sky), parallel to the screen,
    or any direction (below the floor too); the first three jittered by up to 1e-3 rad."""
    u = [min(1.0, max(0.0, float(x))) for x in u]
    base = list(u[:N_LAMP_UNIT])
    base[1] = (1 + 2 * base[1]) / 3                  # a volume, never the scene's fog
    case = lamp_case_from_unit(base, max_samples)
    v = u[N_LAMP_UNIT:]
    aim = SUN_AIMS[min(len(SUN_AIMS) - 1, int(len(SUN_AIMS) * v[0]))]
    view = _unit(np.subtract(case.target, case.camera))
    jitter = 1e-3 * (2 * np.array(v[2:5]) - 1)
    if aim == "grazing" and case.fog == "cube":
        m = case.to_world()[:3, :3]
        normal = _unit(m[:, min(2, int(3 * v[1]))])
        tangent = _unit(np.cross(normal, _unit_dir(v[2], v[3])))
        axis = _unit(tangent + 1e-3 * (2 * v[4] - 1) * normal)
    elif aim in ("sky", "grazing"):
        axis = _unit_dir(v[1], 0.5 + (5 + 80 * v[2]) / 180)
    elif aim == "view axis":
        axis = _unit(view + jitter)
    elif aim == "behind":
        axis = _unit(-view + jitter)
    elif aim == "screen-parallel":
        axis = _unit(np.cross(view, _unit_dir(v[1], v[2])))
    else:
        axis = _unit_dir(v[1], v[2])
    sun = Lamp("sun", (0.0, 0.0, 0.0), tuple(float(x) for x in -axis), 1 + 9 * v[3], 0.0,
               aim=aim)
    return replace(case, lamps=(sun, *case.lamps[1:]))


def random_sun_case(rng: np.random.Generator) -> LampCase:
    """A uniformly drawn sun-family case."""
    return sun_case_from_unit(rng.random(N_SUN_UNIT))


def random_lamp_case(rng: np.random.Generator) -> LampCase:
    """A uniformly drawn lamps-family case."""
    return lamp_case_from_unit(rng.random(N_LAMP_UNIT))


def _rgb(v) -> dict:
    return {"type": "rgb", "value": [float(x) for x in np.broadcast_to(v, 3)]}


def _texture(name: str, seed: int) -> dict:
    """A lamp's texture drawn from ``seed``: a checkerboard (to_uv scale 1 .. 8, grey or
    coloured squares) or an h x w bitmap (2 .. 6 a side, nearest filter)."""
    import mitsuba as mi
    rng = np.random.default_rng(seed)
    if name == "checker":
        s = float(rng.uniform(1, 8))
        c = rng.random((2, 1 if rng.random() < 0.5 else 3))
        return {"type": "checkerboard", "color0": _rgb(c[0]), "color1": _rgb(c[1]),
                "to_uv": mi.ScalarTransform4f().scale([s, s, 1.0])}
    h, w = rng.integers(2, 7, 2)
    a = np.repeat(rng.random((h, w, 1)), 3, 2) if name == "grey" else rng.random((h, w, 3))
    return {"type": "bitmap", "bitmap": mi.Bitmap(a.astype(np.float32)),
            "filter_type": "nearest"}


def _lamp_dict(lamp: Lamp) -> dict:
    import mitsuba as mi
    if lamp.kind == "sun":
        return {"type": "directional", "direction": list(lamp.target),
                "irradiance": _rgb(lamp.intensity)}
    if lamp.kind == "point":
        return {"type": "point", "position": list(lamp.position),
                "intensity": _rgb(lamp.intensity)}
    axis = np.subtract(lamp.target, lamp.position)
    up = [0, 1, 0] if abs(axis[1]) < 0.9 * np.linalg.norm(axis) else [1, 0, 0]
    look = mi.ScalarTransform4f().look_at(origin=list(lamp.position), target=list(lamp.target),
                                         up=up)
    if lamp.kind == "spot":
        d = {"type": "spot", "cutoff_angle": lamp.angle, "beam_width": 0.7 * lamp.angle,
             "to_world": look, "intensity": _rgb(lamp.intensity)}
        key = "texture"
    else:
        d = {"type": "projector", "fov": lamp.angle, "scale": lamp.intensity, "to_world": look}
        key = "irradiance"
    if lamp.texture:
        d[key] = _texture(lamp.texture, lamp.seed)
    return d


def _lamp_scene(case: LampCase) -> dict:
    """The lamps-family scene dict (``LampCase``)."""
    import mitsuba as mi
    inside = case.fog == "scene" or case.margin(case.camera) < 0
    d = _scene(case.camera, case.target, case.width, case.height, case.occluder,
               {"type": "ref", "id": "fog"} if inside else None)
    scale = max(case.sigma_t) or 1.0           # an RGB spectrum in [0, 1] (load_dict)
    d["fog"] = {"type": "homogeneous", "id": "fog", "scale": scale,
                "sigma_t": _rgb(np.divide(case.sigma_t, scale)), "albedo": case.albedo,
                "phase": {"type": "hg", "g": case.g}}
    if case.fog != "scene":
        d["volume"] = {"type": case.fog, "to_world": mi.ScalarTransform4f(case.to_world()),
                       "bsdf": {"type": "null"}, "interior": {"type": "ref", "id": "fog"}}
    d.update({f"lamp{i}": _lamp_dict(lp) for i, lp in enumerate(case.lamps)})
    return d


def peak_intensity(lamp: Lamp) -> np.ndarray:
    """RGB upper bound of the lamp's radiant intensity over all directions (W/sr): a spot's
    intensity x its texture's maximum; a projector's ``pi scale E / cos^3`` at the corners of
    its frame (``tan^2 = tan^2(fov / 2) (1 + aspect^2)``, aspect >= 1 either way round)."""
    tex = _texture(lamp.texture, lamp.seed) if lamp.texture else None
    e = (np.ones(3) if tex is None else
         np.maximum(tex["color0"]["value"], tex["color1"]["value"]) if "color0" in tex else
         np.asarray(tex["bitmap"]).reshape(-1, 3).max(0))
    if lamp.kind != "projector":
        return lamp.intensity * e
    h, w = (1, 1) if tex is None else np.asarray(tex["bitmap"]).shape[:2]
    tan2 = math.tan(math.radians(lamp.angle) / 2) ** 2 * (1 + max(w / h, h / w) ** 2)
    return math.pi * lamp.intensity * e * (1 + tan2) ** 1.5


def unweighted(case: LampCase) -> LampCase:
    """``case`` with each lamp an isotropic point of its ``peak_intensity`` (those expected
    to be skipped left out), for ``unshadowed``."""
    skips = _expected_skips(case)
    return replace(case, lamps=tuple(
        lp if lp.kind == "sun" else
        Lamp("point", lp.position, lp.position, tuple(peak_intensity(lp)), 0.0)
        for i, lp in enumerate(case.lamps) if f"lamp{i}" not in skips))


def refusal(case) -> str | None:
    """What the ``SceneError`` of a case the renderer refuses by design (docs/design.md §4)
    says, or None: a camera on the volume's boundary, a lamp outside a chromatic volume, or
    so far outside that sigma_t x its distance to the far corner of the volume's bounding
    box exceeds ``volume.MAX_SHINING_IN``."""
    from epi_scatter.volume import MAX_SHINING_IN
    if not isinstance(case, LampCase) or case.fog == "scene":
        return None
    if abs(case.margin(case.camera)) < 1e-6 * case.size:
        return "lies on the boundary"
    outside = [lp.position for lp in case.lamps
               if lp.kind != "sun" and case.margin(lp.position) > 0]
    if outside and len(set(case.sigma_t)) > 1:
        return "is chromatic"
    m = case.to_world()
    local = np.array(np.meshgrid(*[[-1.0, 1.0]] * 3)).reshape(3, -1).T
    corners = local @ m[:3, :3].T + m[:3, 3]
    lo, hi = ((corners.min(0), corners.max(0)) if case.fog == "cube" else
              (m[:3, 3] - case.size, m[:3, 3] + case.size))
    box = np.array(np.meshgrid(*zip(lo, hi))).reshape(3, -1).T
    if any(case.sigma_t[0] * np.linalg.norm(box - p, axis=1).max() > MAX_SHINING_IN
           for p in outside):
        return "move it closer"
    return None


NEAR_CLIP = 0.01                # Mitsuba's default near clip (the scenes here keep it)


def known_failure(case) -> str | None:
    """Why the case may be outside what the method handles (a label: the case is checked as
    any other, its failures counted apart), or None.

    sigma_t near > 1 (camera rays start at the near clip, ``start >= near``): the render
    multiplied the in-scatter by exp(sigma_t start) (volpath's rays start there), which
    amplified the tables' error, relative to the kernel's peak over the whole segment
    camera-light, by that factor. Found by this suite with the light inside the near-clip
    sphere (relMSE 0.06 .. 1e94) and just outside it (D = 0.013 .. 0.042: relMSE 0.06 .. 1e3).
    sigma_t entry > 1: the same factor where the camera rays enter a fog volume from outside,
    ``start >= entry`` (the camera's distance to the volume, ``LampCase.margin``). Found by
    the lamps family: a point light inside a sphere of sigma_t 13.4, the camera 2.45 outside
    (relMSE 1.07; 2.9e-4 at 1.0 outside, 1e-7 at 0.05). Since the tables' rows start at the
    rays' start (``lowrank.Start``: the factor is exp(sigma_t (start - s(beta))), s the rows'
    start), what is left of the class is rays that start well beyond s (a wide image column,
    a fog volume's entry far from its nearest point), which ``envelope.table_error`` measures
    and names; the label stays while seed 0 has such a failure (reports/stress_summary.md).
    """
    if np.max(case.sigma_t) * NEAR_CLIP > 1.0:
        return "sigma_t near > 1: table error x exp(sigma_t start)"
    if (isinstance(case, LampCase) and case.fog != "scene"
            and np.max(case.sigma_t) * case.margin(case.camera) > 1.0):
        return "sigma_t entry > 1: table error x exp(sigma_t start)"
    return None


SHAPES_SIZE = 10.0              # the floor's side: the shapes' extent
COARSE_CELLS = 8                # fewer gamma cells than this over a visible segment: coarse
COARSE = "coarse visibility: only 0 <= ours <= 1.1 x unshadowed is guaranteed"


DEFAULTS = "default settings: the README's promise (in-scatter relMSE <= 2e-4)"
DEFAULTS_BOUND = 2e-4


def error_bound(case: Case) -> tuple[float, str]:
    """In-scatter (floored) relMSE bound against the oracle and its reason.

    Coarse visibility (< 64 gamma samples, < 16 slices, the 64^2 shadow map, or the shapes,
    SHAPES_SIZE across, spanning < COARSE_CELLS gamma cells of ~pi / gamma_samples seen from
    the light; also, in ``check_case``, a visible segment spanning < COARSE_CELLS cells): V of
    whole leaves or slices may be anything in [0, 1] near edges, so only the range is
    guaranteed: returns ``math.inf`` here and ``check_case`` uses ``range_bound``
    (derivation: ``range_bound``). (Far lights, D ~ 1e3: relMSE 0.011 .. 0.021 at 128 .. 256
    gamma samples, 7e-5 at 4096.)
    The others, measured by ``epi-scatter stress --cases 1000 --seed 0 --steps 256`` (the
    worst case of each class without the ``known_failure`` label, reports/stress_summary.md):
    rank 1, a separable kernel: <= 1, by derivation: the best rank-1 fit of the kernel grid
    (Eckart-Young) leaves each row an error no larger than the row, so the error is at most the
    signal (measured worst 0.132 of 10 cases, sigma_t D = 47). Rank 2..3: <= 0.1 (measured
    worst 0.0128 of 23). Otherwise ("resolved settings": rank >= 4, >= 64 gamma samples, >= 16
    slices, trace) <= 0.01 (measured worst 3.7e-4 of 146, g = 0.94). The former class "|g| >
    0.9: <= 3" is gone: ``lowrank.peak_grid`` resolves the peak, and such cases fall in the
    classes of their settings (no case of the run is over its bound without a warning).
    The defaults family (``Case.defaults``): ``DEFAULTS_BOUND``, the README's promise, whatever
    the visibility (``check_case`` does not call such a case coarse).
    """
    if getattr(case, "defaults", False):
        return DEFAULTS_BOUND, DEFAULTS
    if (case.gamma_samples < 64 or (case.slices or 16) < 16 or case.rectification == "resample"
            or SHAPES_SIZE / case.distance * case.gamma_samples / math.pi < COARSE_CELLS):
        return math.inf, coarse_reason(case)
    if case.rank == 1:
        return 1.0, "rank 1: a separable kernel"
    if case.rank < 4:
        return 0.1, "rank 2..3: kernel approximation"
    return 0.01, "resolved settings"


COARSE_WEIGHTS = "coarse visibility, a light shining into the fog volume: no bound"


def coarse_reason(case) -> str:
    """COARSE, or COARSE_WEIGHTS for a ``LampCase`` with a lamp outside its fog volume: the
    weight ``exp(sigma_t r_in)`` of a blended slice's light ray (``volume.ShiningIn``) is not
    that of the pixel's own, and may undo more attenuation than the pixel's kernel has, so
    ``range_bound`` does not hold (spot and texture weights stay below ``peak_intensity``,
    which ``unweighted`` uses: it does)."""
    if isinstance(case, LampCase) and case.fog != "scene" and any(
            lp.kind != "sun" and case.margin(lp.position) > 0 for lp in case.lamps):
        return COARSE_WEIGHTS
    return COARSE


def range_bound(ref: np.ndarray, free: np.ndarray, unshadowed_scale: float) -> float:
    """The floored relMSE of the worst image in ``[0, 1.1 U]`` per channel (U the unshadowed
    in-scatter ``free``; 10 % for the tables' error): what coarse visibility guarantees."""
    r, u = np.asarray(ref, np.float64), 1.1 * np.asarray(free, np.float64)
    worst = np.where(u - r > r, u, 0.0)
    return floored_relmse(r, worst, unshadowed_scale)


def unshadowed_inscatter(case: Case, rays) -> np.ndarray:
    """In-scatter (H, W) of the case's camera segments [start, depth] with nothing occluding
    the light: ``sigma_s I Int rho / |x - L|^2 exp(-sigma_t (t + |x - L|)) dt`` from the ray
    origin (as ``validation.oracle.inscatter_brute_force``, which it matches within 2e-6 on
    4 random cases), vectorised: 8-point Gauss-Legendre on panels graded geometrically around the point nearest to
    the light, ``tc +- b 2^k``, k = -6 .. 60."""
    from validation.oracle import hg_phase
    w = np.asarray(rays.direction, np.float64).T
    start, depth = np.asarray(rays.start, np.float64), np.asarray(rays.depth, np.float64)
    o = np.add(CAMERA, start[:, None] * w)
    t_max = depth - start
    tc = np.clip(np.einsum("ij,ij->i", np.subtract(case.light, o), w), 0.0, t_max)
    b = np.maximum(np.linalg.norm(np.subtract(case.light, o + tc[:, None] * w), axis=1), 1e-12)
    ks = 2.0 ** np.arange(-6, 61)
    pts = np.concatenate([np.zeros((len(w), 1)), t_max[:, None], tc[:, None],
                          tc[:, None] - b[:, None] * ks, tc[:, None] + b[:, None] * ks], axis=1)
    pts = np.sort(np.clip(pts, 0.0, t_max[:, None]), axis=1)
    xg, wg = np.polynomial.legendre.leggauss(8)
    lo, hi = pts[:, :-1, None], pts[:, 1:, None]
    t = 0.5 * (hi - lo) * xg + 0.5 * (hi + lo)                       # (rays, panels, 8)
    v = np.asarray(case.light) - (o[:, None, None, :] + t[..., None] * w[:, None, None, :])
    d = np.maximum(np.linalg.norm(v, axis=-1), 1e-300)
    cos_th = np.einsum("rpkc,rc->rpk", v, w) / d
    # a node on the light (a ray through it: a core pixel, which check_case leaves out) is inf
    with np.errstate(under="ignore", over="ignore", divide="ignore"):
        f = hg_phase(cos_th, case.g) / d ** 2 * np.exp(-case.sigma_t * (t + d))
        total = np.sum(0.5 * (hi - lo) * wg * f, axis=(1, 2))
    return (case.sigma_t * case.albedo * 10.0 * total).reshape(case.height, case.width)


def _scale(a: np.ndarray) -> float:
    """P99 of |a| over its finite values, else their maximum, else 0."""
    v = np.abs(np.asarray(a, np.float64)).ravel()
    v = v[np.isfinite(v)]
    return float(np.percentile(v, 99) or v.max()) if v.size else 0.0


def floored_relmse(ref: np.ndarray, test: np.ndarray, unshadowed_scale: float) -> float:
    """relMSE with the scale floored at the unshadowed level:
    ``mean((t - r)^2 / (r^2 + eps S^2))``, ``S = max(P99(|r|), P99(|U|))`` (a P99 of 0: the
    maximum; S = 1 only if both images are 0), eps =
    ``metrics.RELMSE_EPS``, U the case's in-scatter without occluders (``unshadowed_inscatter``).
    Where the reference itself is bright (S = P99(|r|)) it is ``metrics.relmse``; where the
    occluders leave it nearly black, an error counts relative to the light the shadow removed,
    not to the residue (a 1e-18 leak at a silhouette over a 1e-36 reference is not a failure,
    a leak of 10 % of U over 1 % of the pixels is: relMSE 0.1)."""
    from validation import metrics
    r, t = np.asarray(ref, np.float64), np.asarray(test, np.float64)
    S = max(_scale(r), unshadowed_scale) or 1.0
    with np.errstate(over="ignore"):
        return float(np.mean(((t - r) / S) ** 2 / ((r / S) ** 2 + metrics.RELMSE_EPS)))


def check_case(case, steps: int = 1024) -> dict:
    """Render ``case`` (a ``Case`` or a ``LampCase``) and check it (module docstring).
    Returns a JSON-able record: the case, ``finite``, ``non_negative``, ``max_iterations`` /
    ``iteration_bound`` (the worst pass), ``unfinished`` rays, ``relmse_raw`` (in-scatter
    ``metrics.relmse``, light-core pixels excluded: ``core_pixels``), ``relmse`` (the same
    floored at the unshadowed scale, ``floored_relmse``; checked against ``bound``),
    ``unshadowed_scale``, ``weighted_share`` (its P99 with the lamps' weights against
    without, ``unshadowed``), ``bound``, ``reason``, ``parts_error`` (the lights' parts summed
    against the in-scatter, relative to its maximum), ``skipped`` (lamp id: why),
    ``warnings`` (the keys of ``Result.warnings``), ``ok``, ``failures`` (what failed; "error":
    over the bound without a warning), ``seconds``. A case that ``refusal`` expects the renderer to
    refuse records ``refused`` (the SceneError) instead, and fails if it renders."""
    from validation import metrics
    from validation.oracle import load_setup
    from epi_scatter.pipeline import render
    from epi_scatter.scene import SceneError, load_scene
    t0 = time.perf_counter()
    rec = {"case": asdict(case)}
    expected = refusal(case)
    try:
        r = render(load_scene(scene_of(case)), settings_of(case))
    except SceneError as exc:
        if expected is None or expected not in str(exc):
            raise
        rec.update(refused=expected, error=str(exc), failures=[], ok=True, relmse=0.0,
                   warnings=[], seconds=time.perf_counter() - t0)
        return rec
    rec["warnings"] = sorted(r.warnings)
    rec["finite"] = bool(np.all(np.isfinite(r.image)))
    rec["non_negative"] = bool(np.all(r.image >= 0))
    walks = [(int(lr.stages[p + "iterations"].max()), 2 * lr.stages[p + "rectified"].shape[1])
             for lr, p in _passes(r)]
    rec["max_iterations"], rec["iteration_bound"] = max(
        walks, key=lambda w: w[0] / w[1], default=(0, 2 * case.gamma_samples))
    rec["unfinished"] = sum(int(np.sum(lr.stages[p + "unfinished"])) for lr, p in _passes(r))
    w = np.asarray(r.parts["rays"].direction, np.float64).T
    core = np.zeros((case.height, case.width), bool)
    origin = CAMERA if isinstance(case, Case) else case.camera
    for light in _positions(case):
        to_light = np.subtract(light, origin)
        cos_b = w @ to_light / max(np.linalg.norm(to_light), 1e-300)
        core |= (np.abs(cos_b) > math.cos(CORE)).reshape(core.shape)
    rec["core_pixels"] = int(core.sum())
    free, peak = unshadowed(case, r.parts["rays"], steps)
    tol = settings_of(case).table_tolerance
    lit = ~core & np.all(np.isfinite(free) & np.isfinite(peak), axis=-1)
    ref, rec["oracle_steps"], rec["oracle_change"] = converged_reference(
        load_setup(scene_of(case)), steps, ~core,
        max(_scale(free[lit]), tol * _scale(peak[lit])) if lit.any() else 0.0)
    keep = ~core & np.all(np.isfinite(ref), axis=-1)
    rec["oracle_nonfinite"] = int(np.sum(~np.all(np.isfinite(ref), axis=-1) & ~core))
    rec["bound"], rec["reason"] = error_bound(case)
    rec["gamma_cells"] = math.inf
    for lr, p in _passes(r):
        span = (lr.stages[p + "gamma_max"] - lr.stages[p + "gamma_min"]).reshape(core.shape)
        span = span[keep & (span > 0)]           # a ray missing the fog volume: no segment
        if span.size:
            rec["gamma_cells"] = min(rec["gamma_cells"],
                                     float(span.min() / lr.parts[p + "rectified"].dgamma))
    if rec["gamma_cells"] < COARSE_CELLS and not getattr(case, "defaults", False):
        rec["bound"], rec["reason"] = math.inf, coarse_reason(case)
    if keep.any() and rec["finite"]:
        rec["relmse_raw"] = metrics.compute("relmse", ref[keep], r.inscatter[keep])
        rec["unshadowed_scale"] = max(_scale(free[keep]), tol * _scale(peak[keep]))
        rec["weighted_share"] = _scale(free[keep]) / (_scale(peak[keep]) or 1.0)
        rec["relmse"] = floored_relmse(ref[keep], r.inscatter[keep], rec["unshadowed_scale"])
        if rec["reason"] == COARSE:
            rec["bound"] = range_bound(ref[keep], peak[keep], rec["unshadowed_scale"])
    else:
        rec["relmse_raw"] = rec["relmse"] = 0.0 if rec["finite"] else math.inf
        if rec["reason"] == COARSE:
            rec["bound"] = 0.0
    parts = sum((lr.inscatter.astype(np.float64) for lr in r.lights.values()),
                np.zeros(r.inscatter.shape))
    rec["parts_error"] = float(np.abs(parts - r.inscatter).max()
                               / max(float(np.abs(r.inscatter).max()), 1e-300))
    rec["skipped"] = {lid: lr.skipped["light"] for lid, lr in r.lights.items()
                      if "light" in lr.skipped}
    skips_ok = all(not np.any(r.lights[lid].inscatter) for lid in rec["skipped"]) and all(
        want in rec["skipped"].get(lid, "") for lid, want in _expected_skips(case).items()
        if lid in r.lights)
    rec["known_failure"] = known_failure(case)
    fails = [name for name, bad in (
        ("not refused", expected is not None),
        ("non-finite", not rec["finite"]), ("negative", not rec["non_negative"]),
        ("iterations", rec["max_iterations"] > rec["iteration_bound"]),
        ("unfinished", rec["unfinished"] > 0), ("error", over_bound(rec) and not rec["warnings"]),
        ("reference", not rec["oracle_change"] <= REF_CHANGE),
        ("parts", not rec["parts_error"] <= PARTS_TOL), ("skip", not skips_ok)) if bad]
    rec["failures"], rec["ok"] = fails, not fails
    rec["seconds"] = time.perf_counter() - t0
    return rec


REF_CHANGE = 1e-5               # the oracle's steps double until its in-scatter changes less
REF_DOUBLINGS = 7               # (relMSE) than this, 1/20 of the README's 2e-4, at most this often


def converged_reference(oracle, steps: int, keep: np.ndarray, floor: float) -> tuple:
    """(in-scatter, steps, change): the oracle's in-scatter (``shadow_epsilon = 0``) at
    ``steps`` x 2^k, k the first of 1 .. REF_DOUBLINGS whose relMSE against k - 1 over the
    finite pixels of ``keep``, floored as the check floors it (``floored_relmse``, scale at
    least ``floor``: the unshadowed one), is at most REF_CHANGE (change: that figure; the
    last one where it never is). A reference is only a judge where it has converged: the oracle's quadrature
    in gamma spreads its points over the whole segment, which for a far light and rays to
    the far clip puts the scene's shadows within a step or two (such a case moved by 4e-3
    from 256 to 2048 steps)."""
    from validation.oracle import render_oracle
    ref = render_oracle(oracle, steps=steps, shadow_epsilon=0.0).inscatter
    change = math.inf
    for _ in range(REF_DOUBLINGS):
        steps *= 2
        finer = render_oracle(oracle, steps=steps, shadow_epsilon=0.0).inscatter
        ok = keep & np.all(np.isfinite(ref) & np.isfinite(finer), axis=-1)
        change = floored_relmse(finer[ok], ref[ok], floor) if ok.any() else 0.0
        ref = finer
        if change <= REF_CHANGE:
            break
    return ref, steps, float(change)


PARTS_TOL = 1e-6                # the lights' parts summed, relative to the in-scatter's maximum


def over_bound(rec: dict) -> bool:
    """The case's error is over its bound (a NaN too). Such a case fails (``"error"``) only
    when its render does not warn (``rec["warnings"]``): a render may be wrong where it says
    so (issue 20), never silently."""
    return not rec["relmse"] <= rec["bound"]


def verdict(rec: dict) -> str | None:
    """Where a checked case falls: "within" its bound and silent, "warned" (over and warned),
    "silent" (over without a warning: must not happen), and, within its bound but warned,
    "false alarm" where it is within the promise the warnings speak of too (WARNED_LEVEL),
    "warned, looser bound" where only a drawn setting's looser class bound holds it (the
    warning said rightly that the image is outside the promise); None for a refusal or an
    exception."""
    if "reason" not in rec:
        return None
    if over_bound(rec):
        return "warned" if rec["warnings"] else "silent"
    if not rec["warnings"]:
        return "within"
    return "false alarm" if rec["relmse"] <= WARNED_LEVEL else "warned, looser bound"


def unshadowed(case, rays, steps: int) -> tuple:
    """(free, peak), HxWx3: the in-scatter of ``case`` with nothing occluding the lights, and
    with each lamp an isotropic point of its peak intensity too (``unweighted``; a ``Case``:
    ``unshadowed_inscatter`` both). ``check_case`` floors the relMSE at ``free``'s scale and
    at ``Settings.table_tolerance`` x ``peak``'s, the tables' nominal relative error: they
    approximate the unweighted kernel, whatever part of a segment a weight (a spot's cone, a
    projector's frame, a texture) leaves lit. (At the default table settings their error is
    larger: 1.2 % of ``peak`` per pixel, measured with a projector's beam in fog of sigma_t D
    = 14 seen from behind it, where the frame removes the kernel's peak; 0 with kernel_grid
    256^2, rank 16, 8192 table samples. The floor does not hide that: such cases fail.)
    ``peak`` bounds what coarse visibility may give (``range_bound``)."""
    from validation.oracle import load_setup, render_oracle
    if isinstance(case, Case):
        free = np.repeat(unshadowed_inscatter(case, rays)[..., None], 3, axis=-1)
        return free, free
    return tuple(render_oracle(load_setup(scene_of(c)), steps=steps, shadow_epsilon=0.0,
                               shadows=False).inscatter for c in (case, unweighted(case)))


def _passes(r) -> list:
    """(LightResult, stage prefix) of every epipolar pass of ``r`` (a coloured texture: one
    per channel, ``r/``, ``g/``, ``b/``)."""
    return [(lr, p) for lr in r.lights.values() for p in ("", "r/", "g/", "b/")
            if p + "iterations" in lr.stages]


def _positions(case) -> list:
    return [case.light] if isinstance(case, Case) else [lp.position for lp in case.lamps
                                                        if lp.kind != "sun"]


def _expected_skips(case) -> dict:
    """Lamp id -> what its ``skipped["light"]`` must say: a zero intensity or a spot facing
    away from everything the camera sees (``Lamp.away``)."""
    if isinstance(case, Case):
        return {}
    return {f"lamp{i}": "zero intensity" if lp.intensity == 0 else "cone misses the view frustum"
            for i, lp in enumerate(case.lamps) if lp.intensity == 0 or lp.away}


def recorded(task: tuple) -> dict:
    """``check_case(*task)`` (``task`` = (case, steps)); an exception is a failure of the
    case, recorded with its error."""
    case, steps = task
    try:
        return check_case(case, steps)
    except Exception as exc:
        return {"case": asdict(case), "ok": False, "failures": ["exception"],
                "error": f"{type(exc).__name__}: {exc}", "relmse": math.inf}


def run(cases: int, seed: int = 0, progress: bool = True, steps: int = 1024,
        family: str = "point", cluster=None) -> dict:
    """Check ``cases`` random cases of ``family`` (FAMILIES; seed ``seed``), one task each
    (``recorded``), in this process or on ``cluster`` (a ``validation.cluster.Connection``:
    the same records but for their ``seconds``); the summary ``write_summary`` records."""
    from validation.cluster import completed
    draw = FAMILIES[family]
    rng = np.random.default_rng(seed)
    drawn = [draw(rng) for _ in range(cases)]
    records = [None] * cases
    for i, rec, _ in completed(recorded, [(c, steps) for c in drawn], cluster,
                               labels=[f"stress case {i}" for i in range(cases)],
                               desc="stress cases", unit="case", progress=progress):
        records[i] = rec
    return summarise(records, seed, family)


FAMILIES = {"point": random_case, "lamps": random_lamp_case, "sun": random_sun_case,
            "defaults": random_default_case, "blended": random_blended_case}


def _ratio(rec: dict) -> float:
    """Error / bound (0 / 0 = 0)."""
    return rec["relmse"] / rec["bound"] if rec["bound"] > 0 else (0.0 if rec["relmse"] == 0 else math.inf)


VERDICTS = ("within", "warned", "silent", "warned, looser bound", "false alarm")  # ``verdict``'s
WARNED_LEVEL = DEFAULTS_BOUND   # the render's warnings speak of the README's promise (its 2e-4)


def summarise(records: list, seed: int, family: str = "point") -> dict:
    """Counts, failures by class, and per bound class the case worst relative to its bound
    (coarse visibility: each case's own ``range_bound``)."""
    checked = [r for r in records if "reason" in r]
    by_reason = {}
    for rec in checked:
        key = rec["reason"] + (" [known: " + rec["known_failure"] + "]"
                               if rec.get("known_failure") else "")
        cls = by_reason.setdefault(key, {"bound": rec["bound"], "cases": 0, "failed": 0,
                                                   "worst_ratio": -1.0, "worst_relmse": 0.0,
                                                   "worst_relmse_raw": 0.0, "worst_case": None})
        cls["cases"] += 1
        cls["failed"] += not rec["ok"]
        if _ratio(rec) > cls["worst_ratio"]:
            cls.update(worst_ratio=_ratio(rec), bound=rec["bound"], worst_relmse=rec["relmse"],
                       worst_relmse_raw=rec.get("relmse_raw", rec["relmse"]), worst_case=rec["case"])
    worst = max(checked, key=_ratio, default=None)
    verdicts = {v: 0 for v in VERDICTS}
    warned_keys = {}
    for rec in checked:
        verdicts[verdict(rec)] += 1
        for k in {k.split("/")[-1] for k in rec["warnings"]}:     # per case, any light's
            warned_keys[k] = warned_keys.get(k, 0) + 1
    refused = {}
    for rec in records:
        if "refused" in rec:
            refused[rec["refused"]] = refused.get(rec["refused"], 0) + 1
    return {"cases": len(records), "seed": seed, "family": family, "refused": refused,
            "verdicts": verdicts, "warning_keys": warned_keys,
            "warned_cases": [{k: r.get(k) for k in ("case", "relmse", "bound", "reason",
                                                    "warnings")} | {"verdict": verdict(r)}
                             for r in checked if r["warnings"]],
            "failures": [r for r in records if not r["ok"]],
            "failed": sum(not r["ok"] for r in records),
            "known_failures": sum(r.get("known_failure") is not None and not r["ok"]
                                  for r in records),
            "known_cases": sum(r.get("known_failure") is not None for r in records),
            "exceptions": sum("exception" in r["failures"] for r in records),
            "non_finite": sum(not r.get("finite", True) for r in records),
            "negative": sum(not r.get("non_negative", True) for r in records),
            "max_iterations_over_bound": max((r["max_iterations"] / r["iteration_bound"]
                                              for r in records if "iteration_bound" in r), default=0),
            "core_pixels": sum(r.get("core_pixels", 0) for r in records),
            "parts_error_max": max((r["parts_error"] for r in records if "parts_error" in r),
                                   default=0.0),
            "skipped_lights": sum(len(r.get("skipped", ())) for r in records),
            "oracle_nonfinite_pixels": sum(r.get("oracle_nonfinite", 0) for r in records),
            "worst_relative_to_bound": None if worst is None else {
                "relmse": worst["relmse"], "relmse_raw": worst.get("relmse_raw"),
                "bound": worst["bound"], "reason": worst["reason"], "case": worst["case"]},
            "classes": by_reason,
            "seconds": sum(r.get("seconds", 0.0) for r in records)}


def _atomic_write(path: str, text: str) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def write_summary(summary: dict, base: str, command: str = "") -> list[str]:
    """``base``.json (everything) and ``base``.md (a table), each written atomically."""
    _atomic_write(base + ".json", json.dumps(summary, indent=1, default=float) + "\n")
    lines = [f"# Stress summary: {summary['cases']} random cases of the "
             f"{summary.get('family', 'point')} family (seed {summary['seed']})", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    lines += [f"- failed cases: {summary['failed']}, of which labelled known (see "
              f"`validation.stress.known_failure`; {summary['known_cases']} cases carry the "
              f"label): {summary['known_failures']}; exceptions {summary['exceptions']}; non-finite "
              f"images {summary['non_finite']}, negative {summary['negative']}",
              "- refused by design (SceneError, `validation.stress.refusal`): "
              + (", ".join(f"{n} '{why}'" for why, n in sorted(summary.get("refused", {}).items()))
                 or "none"),
              f"- largest tree walk / its bound 2n: {summary['max_iterations_over_bound']:.3g}",
              f"- lights' parts against the in-scatter: largest difference "
              f"{summary.get('parts_error_max', 0.0):.3g} of its maximum (bound {PARTS_TOL:g}); "
              f"skipped lights {summary.get('skipped_lights', 0)}",
              f"- light-core pixels (within {CORE:g} rad of the light or its antipode, no oracle "
              f"value): {summary['core_pixels']}; other pixels where the oracle is not finite: "
              f"{summary['oracle_nonfinite_pixels']}",
              f"- wall time {summary['seconds']:.0f} s", "",
              *_verdict_lines(summary), "",
              "In-scatter relMSE floored at the unshadowed scale (`stress.floored_relmse`); "
              "raw: `metrics.relmse` against the reference's own scale.", "",
              "| bound class | cases | failed | worst relMSE / its bound | floored | raw | its case |",
              "|---|---|---|---|---|---|---|"]
    for reason, c in sorted(summary["classes"].items(), key=lambda kv: kv[0]):
        wc = c["worst_case"]
        lines.append(f"| {reason} | {c['cases']} | {c['failed']} | {c['worst_ratio']:.3g} "
                     f"(bound {c['bound']:.3g}) | {c['worst_relmse']:.3g} | "
                     f"{c['worst_relmse_raw']:.3g} | "
                     + ", ".join(f"{k}={_fmt(v)}" for k, v in wc.items()) + " |")
    if summary["failures"]:
        lines += ["", "## Failures", ""]
        for f in summary["failures"]:
            known = f" ({f['known_failure']})" if f.get("known_failure") else ""
            lines.append(f"- {', '.join(f['failures'])}{known}: relMSE {f.get('relmse', math.nan):.3g}"
                         f" (raw {f.get('relmse_raw', math.nan):.3g}, bound "
                         f"{f.get('bound', math.nan):.3g}) {f.get('error', '')}; "
                         + ", ".join(f"{k}={_fmt(v)}" for k, v in f["case"].items()))
    if summary.get("warned_cases"):
        lines += ["", "## Warned cases", ""]
        for f in summary["warned_cases"]:
            lines.append(f"- {f['verdict']}: relMSE {f['relmse']:.3g} (bound {f['bound']:.3g}, "
                         f"{f['reason']}); {', '.join(f['warnings'])}; "
                         + ", ".join(f"{k}={_fmt(v)}" for k, v in f["case"].items()))
    for extra in summary.get("notes", []):
        lines += ["", extra]
    _atomic_write(base + ".md", "\n".join(lines) + "\n")
    return [base + ".json", base + ".md"]


def _verdict_lines(summary: dict) -> list:
    """The Markdown lines of the warnings' counts (``verdict``)."""
    v = summary.get("verdicts")
    if v is None:
        return []
    looser = v.get("warned, looser bound", 0)
    warned = v["warned"] + looser + v["false alarm"]
    keys = ", ".join(f"{k} {n}" for k, n in sorted(summary["warning_keys"].items())) or "none"
    share = f" ({v['false alarm'] / warned:.0%} of the {warned} warned)" if warned else ""
    return ["Every render knows when it may be wrong (issue 20): each checked case's render "
            "warnings (`Result.warnings`) against its bound. A warning speaks of the README's "
            f"promise (relMSE {WARNED_LEVEL:g}): a warned case within its bound is a false "
            "alarm where its error is within that too, else it was warned rightly of an image "
            "that only a drawn setting's looser class bound holds.", "",
            "| within bound, no warning | over bound, warned | over bound, no warning "
            "(must be 0) | within a looser bound, warned | false alarms (within bound and "
            f"{WARNED_LEVEL:g}, warned) |", "|---|---|---|---|---|",
            f"| {v['within']} | {v['warned']} | {v['silent']} | {looser} | "
            f"{v['false alarm']}{share} |", "", f"Cases warned, by warning: {keys}."]


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}={_fmt(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (tuple, list)):
        return "(" + ", ".join(_fmt(x) for x in v) + ")"
    return str(v)
