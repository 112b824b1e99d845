"""Generate the Mitsuba 3 scene set (XML + metadata JSON) of ``mitsuba_scenes/``.

The XML files are the artefacts (loadable with ``mi.load_file``); this script is how they were
written, so that geometry and metadata (camera-light distance ``D``, ``sigma_t * D``, epipole
class) stay consistent. It needs neither Mitsuba nor Dr.Jit::

    python mitsuba_scenes/generate.py            # rewrites every scene of SCENES
    python mitsuba_scenes/generate.py dense      # only the named stems

Conventions: ``y`` is up, the floor is the plane ``y = 0``. Every surface is an opaque diffuse
BSDF with a constant reflectance (no textures, no interior/exterior media: all rays stay in the
sensor's medium ``fog``). Walls, slats and bars are thin cubes, so both of their sides face
outward (Mitsuba's ``diffuse`` is one-sided).

Lights: one or more emitters, each with an ``id``, of kind ``point``, ``spot`` (optionally with
a ``texture``: Mitsuba's procedural ``checkerboard`` or a ``bitmap``), ``projector`` (a
``bitmap`` irradiance) or ``directional`` (the sun: ``direction``, the way its light travels,
and ``irradiance``; only in a fog bounded by a box, ``fog_box``, which the camera may be
inside). The bitmaps are small PNGs in ``textures/``, written here too (pure
Python, ``write_png``: byte for byte reproducible).
"""
from __future__ import annotations

import json
import math
import random
import struct
import sys
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path

HERE = Path(__file__).resolve().parent
TEXTURE_DIR = "textures"          # bitmaps, relative to the scene files (Mitsuba resolves them so)

DEFAULT_THRESHOLDS = {"relmse": 2e-4, "flip_mean": 0.02, "reason": None}


# --------------------------------------------------------------------------------------------
# Shapes
# --------------------------------------------------------------------------------------------
def _v(p) -> str:
    return ", ".join(_f(x) for x in p)


def _f(x: float) -> str:
    s = f"{x:.6g}"
    return "0" if s == "-0" else s


def _bsdf(rgb) -> str:
    return (f'        <bsdf type="diffuse">\n'
            f'            <rgb name="reflectance" value="{_v(rgb)}"/>\n'
            f'        </bsdf>\n')


def box(lo, hi, rgb=(0.5, 0.5, 0.5)) -> str:
    """Axis-aligned box from corner ``lo`` to corner ``hi`` (Mitsuba cube is [-1, 1]^3)."""
    c = [(a + b) / 2 for a, b in zip(lo, hi)]
    h = [(b - a) / 2 for a, b in zip(lo, hi)]
    assert all(x > 0 for x in h), (lo, hi)
    return (f'    <shape type="cube">\n'
            f'        <transform name="to_world">\n'
            f'            <scale value="{_v(h)}"/>\n'
            f'            <translate value="{_v(c)}"/>\n'
            f'        </transform>\n'
            + _bsdf(rgb) +
            f'    </shape>\n')


def floor(half: float, y: float = 0.0, rgb=(0.5, 0.5, 0.5), cx: float = 0.0, cz: float = 0.0) -> str:
    """Square rectangle in the plane ``y``, normal +y (rectangle is [-1, 1]^2 in xy, normal +z)."""
    return (f'    <shape type="rectangle">\n'
            f'        <transform name="to_world">\n'
            f'            <scale value="{_v((half, half, 1))}"/>\n'
            f'            <rotate x="1" angle="-90"/>\n'
            f'            <translate value="{_v((cx, y, cz))}"/>\n'
            f'        </transform>\n'
            + _bsdf(rgb) +
            f'    </shape>\n')


def sphere(center, radius, rgb=(0.5, 0.5, 0.5)) -> str:
    return (f'    <shape type="sphere">\n'
            f'        <point name="center" value="{_v(center)}"/>\n'
            f'        <float name="radius" value="{_f(radius)}"/>\n'
            + _bsdf(rgb) +
            f'    </shape>\n')


def cylinder(p0, p1, radius, rgb=(0.5, 0.5, 0.5)) -> str:
    """Open cylinder (no caps) from ``p0`` to ``p1``."""
    return (f'    <shape type="cylinder">\n'
            f'        <point name="p0" value="{_v(p0)}"/>\n'
            f'        <point name="p1" value="{_v(p1)}"/>\n'
            f'        <float name="radius" value="{_f(radius)}"/>\n'
            + _bsdf(rgb) +
            f'    </shape>\n')


def disk(center, radius, normal_axis: str = "+y", rgb=(0.5, 0.5, 0.5)) -> str:
    """Disk of ``radius`` at ``center`` facing ``+y`` or ``-y`` (Mitsuba disk: unit, normal +z)."""
    angle = {"+y": -90, "-y": 90}[normal_axis]
    return (f'    <shape type="disk">\n'
            f'        <transform name="to_world">\n'
            f'            <scale value="{_v((radius, radius, 1))}"/>\n'
            f'            <rotate x="1" angle="{angle}"/>\n'
            f'            <translate value="{_v(center)}"/>\n'
            f'        </transform>\n'
            + _bsdf(rgb) +
            f'    </shape>\n')


# --------------------------------------------------------------------------------------------
# Scene description
# --------------------------------------------------------------------------------------------
@dataclass
class Scene:
    name: str
    description: str
    stresses: list[str]
    cam_origin: tuple
    cam_target: tuple
    fov: float
    light: dict | None                # {"type": "point", "position", "intensity"} or spot
    sigma_t: tuple                    # rgb in [0, 1] (or a grey float)
    scale: float                      # effective sigma_t = sigma_t * scale
    albedo: tuple
    phase: dict                       # {"type": "isotropic"} or {"type": "hg", "g": ...}
    shapes: list[str] = field(default_factory=list)
    cam_up: tuple = (0.0, 1.0, 0.0)
    thresholds: dict = field(default_factory=lambda: dict(DEFAULT_THRESHOLDS))
    #: several emitters, each a light dict with an "id" (then ``light`` is None); a scene with
    #: ``light`` has the one emitter ``id="light"``
    lights: list | None = None
    #: bitmaps the scene needs: file name (in TEXTURE_DIR) -> rows of (r, g, b) bytes
    bitmaps: dict = field(default_factory=dict)
    #: fog bounded by a box (corners lo, hi): a null-BSDF cube ``id="fog_box"`` whose interior
    #: is the medium; the sensor references the medium when the camera is inside it
    fog_box: tuple | None = None

    # ---- derived quantities ------------------------------------------------------------
    @property
    def all_lights(self) -> list[dict]:
        if self.lights is None:
            return [dict(self.light, id="light")]
        assert self.light is None and self.lights
        ids = [lt["id"] for lt in self.lights]
        assert len(set(ids)) == len(ids), ids
        return list(self.lights)

    @property
    def light_position(self):
        """The first light's position (the one ``D`` and ``epipole`` describe); None for the
        sun."""
        p = self.all_lights[0].get("position")
        return None if p is None else tuple(p)

    @property
    def D(self) -> float | None:
        """The camera's distance to the first light (None: the sun, at no distance)."""
        L = self.light_position
        return None if L is None else math.dist(self.cam_origin, L)

    @property
    def camera_inside(self) -> bool:
        """The camera is inside the fog box (then the sensor references the medium)."""
        return self.fog_box is not None and all(
            lo < c < hi for c, lo, hi in zip(self.cam_origin, *self.fog_box))

    @property
    def sigma_t_eff(self):
        return [s * self.scale for s in self.sigma_t]

    def epipole(self, aspect: float = 1.0, position=None, towards=None) -> str:
        """Where the light (default: the first) projects: ``on_screen``, ``off_screen`` or
        ``behind_camera``; ``towards``: the point at infinity in that direction instead (the
        sun's epipole: towards the sun, ``-direction``; its anti-epipole: ``direction``)."""
        C, T = self.cam_origin, self.cam_target
        first = self.all_lights[0]
        if towards is None and position is None and first["type"] == "directional":
            towards = tuple(-x for x in first["direction"])
        fwd = _norm(_sub(T, C))
        right = _norm(_cross(fwd, self.cam_up))
        up = _cross(right, fwd)
        if towards is not None:
            d = tuple(towards)
        else:
            d = _sub(self.light_position if position is None else tuple(position), C)
        z = _dot(d, fwd)
        if z <= 0:
            return "behind_camera"
        tx = math.tan(math.radians(self.fov) / 2)   # fov_axis "x" (Mitsuba's default)
        ty = tx / aspect
        x, y = _dot(d, right) / z / tx, _dot(d, up) / z / ty
        return "on_screen" if abs(x) < 1 and abs(y) < 1 else "off_screen"

    # ---- writers -----------------------------------------------------------------------
    def xml(self) -> str:
        out = ['<?xml version="1.0" encoding="utf-8"?>',
               f"<!-- {self.name}: {self.description}",
               "     Generated by mitsuba_scenes/generate.py; metadata in the JSON of the same stem. -->",
               '<scene version="3.0.0">',
               '    <default name="res" value="256"/>',
               '    <default name="spp" value="64"/>',
               "",
               '    <integrator type="volpath">',
               '        <integer name="max_depth" value="2"/>',
               "    </integrator>",
               "",
               '    <medium type="homogeneous" id="fog">']
        if len(set(self.sigma_t)) == 1:
            out.append(f'        <float name="sigma_t" value="{_f(self.sigma_t[0])}"/>')
        else:
            out.append(f'        <rgb name="sigma_t" value="{_v(self.sigma_t)}"/>')
        out.append(f'        <float name="scale" value="{_f(self.scale)}"/>')
        if len(set(self.albedo)) == 1:
            out.append(f'        <float name="albedo" value="{_f(self.albedo[0])}"/>')
        else:
            out.append(f'        <rgb name="albedo" value="{_v(self.albedo)}"/>')
        if self.phase["type"] == "hg":
            out += ['        <phase type="hg">',
                    f'            <float name="g" value="{_f(self.phase["g"])}"/>',
                    "        </phase>"]
        else:
            out.append('        <phase type="isotropic"/>')
        out += ["    </medium>", "",
                '    <sensor type="perspective" id="camera">',
                f'        <float name="fov" value="{_f(self.fov)}"/>',
                '        <transform name="to_world">',
                f'            <lookat origin="{_v(self.cam_origin)}" target="{_v(self.cam_target)}" '
                f'up="{_v(self.cam_up)}"/>',
                "        </transform>"]
        if self.fog_box is None or self.camera_inside:
            out.append('        <ref id="fog" name="medium"/>')
        out += ['        <sampler type="independent">',
                '            <integer name="sample_count" value="$spp"/>',
                "        </sampler>",
                '        <film type="hdrfilm">',
                '            <integer name="width" value="$res"/>',
                '            <integer name="height" value="$res"/>',
                '            <string name="pixel_format" value="rgb"/>',
                '            <rfilter type="box"/>',
                "        </film>",
                "    </sensor>", ""]
        for k, lt in enumerate(self.all_lights):
            if k:
                out.append("")
            out += _emitter_xml(lt)
        if self.fog_box is not None:
            lo, hi = self.fog_box
            c = [(a + b) / 2 for a, b in zip(lo, hi)]
            h = [(b - a) / 2 for a, b in zip(lo, hi)]
            out += ["", "    <!-- the fog's boundary: no surface, the medium inside -->",
                    '    <shape type="cube" id="fog_box">',
                    '        <transform name="to_world">',
                    f'            <scale value="{_v(h)}"/>',
                    f'            <translate value="{_v(c)}"/>',
                    "        </transform>",
                    '        <bsdf type="null"/>',
                    '        <ref name="interior" id="fog"/>',
                    "    </shape>"]
        if self.shapes:
            out.append("")
            out.append("".join(self.shapes).rstrip("\n"))
        out.append("</scene>")
        return "\n".join(out) + "\n"

    def metadata(self) -> dict:
        st = self.sigma_t_eff
        D = self.D
        if any(lt["type"] == "directional" for lt in self.all_lights):
            assert self.fog_box is not None, f"{self.name}: the sun needs a bounded fog"
        return {
            "name": self.name,
            "description": self.description,
            "stresses": list(self.stresses),
            "light": (self.all_lights[0]["type"] if len(self.all_lights) == 1
                      else [lt["type"] for lt in self.all_lights]),
            "lights": [self._light_meta(lt) for lt in self.all_lights],
            "camera_light_distance": None if D is None else round(D, 6),
            "sigma_t": [round(s, 6) for s in st],
            "albedo": [round(a, 6) for a in self.albedo],
            "phase": dict(self.phase),
            "sigma_t_D": None if D is None else [round(s * D, 6) for s in st],
            "epipole": self.epipole(),
            "fog_boundary": None if self.fog_box is None else {
                "id": "fog_box", "type": "cube", "bsdf": "null",
                "lo": list(self.fog_box[0]), "hi": list(self.fog_box[1]),
                "camera_inside": self.camera_inside},
            "reference": {"resolution": [256, 256], "spp": None},
            "thresholds": dict(self.thresholds),
        }

    def _light_meta(self, lt) -> dict:
        if lt["type"] == "directional":         # the sun: a direction, no position
            d = _norm(lt["direction"])
            return {"id": lt["id"], "type": lt["type"], "position": None,
                    "direction": [round(x, 6) for x in d],
                    "camera_light_distance": None, "sigma_t_D": None,
                    "epipole": self.epipole(towards=tuple(-x for x in d)),
                    "anti_epipole": self.epipole(towards=d), "texture": None}
        D = math.dist(self.cam_origin, lt["position"])
        tex = lt.get("texture")
        return {"id": lt["id"], "type": lt["type"],
                "position": [round(x, 6) for x in lt["position"]],
                "camera_light_distance": round(D, 6),
                "sigma_t_D": [round(s * D, 6) for s in self.sigma_t_eff],
                "epipole": self.epipole(position=lt["position"]),
                "texture": None if tex is None else (
                    {"type": "bitmap", "file": f"{TEXTURE_DIR}/{tex['file']}",
                     "filter_type": tex.get("filter_type", "bilinear")}
                    if tex["type"] == "bitmap" else dict(tex))}

    def write(self, directory: Path = HERE) -> None:
        for name, rows in self.bitmaps.items():
            (directory / TEXTURE_DIR).mkdir(exist_ok=True)
            write_png(directory / TEXTURE_DIR / name, rows)
        (directory / f"{self.name}.xml").write_text(self.xml())
        meta_path = directory / f"{self.name}.json"
        meta = self.metadata()
        if meta_path.exists():   # keep what others filled in later (reference spp, thresholds)
            old = json.loads(meta_path.read_text())
            meta["reference"] = old.get("reference", meta["reference"])
            meta["thresholds"] = old.get("thresholds", meta["thresholds"])
        meta_path.write_text(json.dumps(meta, indent=2) + "\n")


def _texture_xml(tex, name: str, indent: str) -> list[str]:
    """A light's texture: ``checkerboard`` (``color0``, ``color1``, ``scale`` of ``to_uv``) or
    ``bitmap`` (``file`` in TEXTURE_DIR, ``filter_type``; sRGB PNG, converted to linear by
    Mitsuba)."""
    if tex["type"] == "checkerboard":
        sx, sy = tex["scale"]
        return [f'{indent}<texture type="checkerboard" name="{name}">',
                f'{indent}    <rgb name="color0" value="{_v(tex["color0"])}"/>',
                f'{indent}    <rgb name="color1" value="{_v(tex["color1"])}"/>',
                f'{indent}    <transform name="to_uv">',
                f'{indent}        <scale x="{_f(sx)}" y="{_f(sy)}"/>',
                f'{indent}    </transform>',
                f'{indent}</texture>']
    if tex["type"] == "bitmap":
        filt = tex.get("filter_type", "bilinear")
        return [f'{indent}<texture type="bitmap" name="{name}">',
                f'{indent}    <string name="filename" value="{TEXTURE_DIR}/{tex["file"]}"/>',
                f'{indent}    <string name="filter_type" value="{filt}"/>',
                f'{indent}</texture>']
    raise ValueError(tex["type"])


def _emitter_xml(lt: dict) -> list[str]:
    """One ``point``, ``spot`` (optional ``texture``), ``projector`` or ``directional``
    emitter with its id."""
    head = f'    <emitter type="{lt["type"]}" id="{lt["id"]}">'
    if lt["type"] == "directional":
        x, y, z = (_f(c) for c in lt["direction"])
        return [head,
                f'        <vector name="direction" x="{x}" y="{y}" z="{z}"/>',
                f'        <rgb name="irradiance" value="{_v(lt["irradiance"])}"/>',
                "    </emitter>"]
    if lt["type"] == "point":
        return [head,
                f'        <point name="position" value="{_v(lt["position"])}"/>',
                f'        <rgb name="intensity" value="{_v(lt["intensity"])}"/>',
                "    </emitter>"]
    frame = ['        <transform name="to_world">',
             f'            <lookat origin="{_v(lt["position"])}" target="{_v(lt["target"])}" '
             f'up="{_v(lt.get("up", (0, 1, 0)))}"/>',
             "        </transform>"]
    if lt["type"] == "spot":
        out = [head] + frame + [
            f'        <float name="cutoff_angle" value="{_f(lt["cutoff_angle"])}"/>',
            f'        <float name="beam_width" value="{_f(lt["beam_width"])}"/>',
            f'        <rgb name="intensity" value="{_v(lt["intensity"])}"/>']
        if lt.get("texture"):
            out += _texture_xml(lt["texture"], "texture", "        ")
        return out + ["    </emitter>"]
    if lt["type"] == "projector":
        return ([head] + frame + [f'        <float name="fov" value="{_f(lt["fov"])}"/>',
                                  f'        <float name="scale" value="{_f(lt["scale"])}"/>']
                + _texture_xml(lt["texture"], "irradiance", "        ") + ["    </emitter>"])
    raise ValueError(lt["type"])


def write_png(path: Path, rows) -> None:
    """8-bit RGB PNG of ``rows`` (a list of rows of (r, g, b) ints), pure Python: zlib level 9,
    no timestamps or other chunks, so the same rows always give the same bytes."""
    h, w = len(rows), len(rows[0])
    raw = b"".join(b"\x00" + bytes(c for px in row for c in px) for row in rows)

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))
    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))
    Path(path).write_bytes(png)


def _sub(a, b):
    return tuple(x - y for x, y in zip(a, b))


def _dot(a, b):
    return sum(x * y for x, y in zip(a, b))


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _norm(a):
    n = math.sqrt(_dot(a, a))
    return tuple(x / n for x in a)


def grey(x):
    return (x, x, x)


# --------------------------------------------------------------------------------------------
# The scenes
# --------------------------------------------------------------------------------------------
def shafts_point() -> Scene:
    shapes = [floor(16.0, rgb=grey(0.5))]
    # A grate 1.2 below the light: thin slats along z (seen nearly edge-on by the camera, so
    # every gap gives a separate sheet of light) crossed by a few bars along x.
    y0, y1, half, pitch, w = 2.9, 3.0, 1.65, 0.3, 0.06
    n = int(round(2 * half / pitch))
    for i in range(n + 1):
        c = -half + i * pitch
        shapes.append(box((c - w, y0, -half), (c + w, y1, half), grey(0.6)))           # along z
    for c in (-half, -0.55, 0.55, half):
        shapes.append(box((-half - w, y1, c - w), (half + w, y1 + 0.1, c + w), grey(0.6)))  # along x
    return Scene(
        name="shafts_point",
        description="Point light 1.2 above a square grate of thin crossed slats: a dense fan of "
                    "thin light shafts down to the floor (the default demo scene).",
        stresses=["many thin shafts", "high-frequency shadow map", "light on screen (halo)"],
        cam_origin=(0.0, 1.8, 9.0), cam_target=(0.0, 2.0, 0.0), fov=55.0,
        light={"type": "point", "position": (0.0, 4.2, 0.0), "intensity": grey(60.0)},
        sigma_t=grey(1.0), scale=0.12, albedo=grey(0.8), phase={"type": "isotropic"},
        shapes=shapes)


def spot_window() -> Scene:
    shapes = [floor(12.0, rgb=grey(0.5))]
    # Wall x in [-0.1, 0.1], z in [-5, 5], y in [0, 5], window z in [-1, 1], y in [1.5, 3].
    t, z0, z1, y0, y1, H, Z = 0.1, -1.0, 1.0, 1.5, 3.0, 5.0, 5.0
    wall = grey(0.6)
    shapes += [box((-t, 0.0, -Z), (t, y0, Z), wall),          # below the window
               box((-t, y1, -Z), (t, H, Z), wall),            # above
               box((-t, y0, -Z), (t, y1, z0), wall),          # left
               box((-t, y0, z1), (t, y1, Z), wall),           # right
               box((-0.06, y0, -0.1), (0.06, y1, 0.1), wall),                     # mullion
               box((-0.06, 2.25 - 0.1, z0), (0.06, 2.25 + 0.1, z1), wall)]         # transom
    return Scene(
        name="spot_window",
        description="Spot light outside a wall shining through a four-pane window into the room "
                    "seen by the camera: four beams cut out of the spot cone.",
        stresses=["spot cone and angular falloff", "window-shaped shafts", "light hidden behind a wall"],
        cam_origin=(5.5, 1.5, -2.5), cam_target=(0.8, 1.3, 0.5), fov=60.0,
        light={"type": "spot", "position": (-4.0, 4.6, 0.6), "target": (0.0, 2.25, 0.0),
               "cutoff_angle": 28.0, "beam_width": 18.0, "intensity": grey(1200.0)},
        sigma_t=grey(1.0), scale=0.15, albedo=grey(0.9), phase={"type": "isotropic"},
        shapes=shapes)


def facing_light() -> Scene:
    shapes = [floor(12.0, rgb=grey(0.5))]
    L = (0.0, 2.5, -5.0)
    C = (0.6, 1.7, 5.0)
    # Thin rods radiating from a hub slightly off the camera-light axis, 1.2 in front of the
    # light (a "wheel" without rim): their shadow sheets are nearly epipolar planes, seen by the
    # camera as dark rays radiating from the light. Two spheres further out cast cones.
    a = _norm(_sub(C, L))
    e1 = _norm(_cross(a, (0.0, 1.0, 0.0)))
    e2 = _cross(e1, a)
    hub = [l + 1.2 * ai + 0.15 * x + 0.1 * y for l, ai, x, y in zip(L, a, e1, e2)]
    for k in range(9):
        phi = 2 * math.pi * (k + 0.3) / 9
        d = [math.cos(phi) * x + math.sin(phi) * y for x, y in zip(e1, e2)]
        p0 = tuple(h + 0.35 * di for h, di in zip(hub, d))
        p1 = tuple(h + 2.3 * di for h, di in zip(hub, d))
        shapes.append(cylinder(p0, p1, 0.04, grey(0.6)))
    for c, r in (((1.1, 3.4, -3.0), 0.3), ((-1.3, 1.5, -3.4), 0.25)):
        shapes.append(sphere(c, r, grey(0.7)))
    return Scene(
        name="facing_light",
        description="Camera looking at a point light (light on screen, epipole inside the "
                    "image), forward-scattering HG g = 0.6; rods radiating in front of the light "
                    "and two spheres cast shadow shafts toward the camera.",
        stresses=["epipole on screen", "beta -> 0 halo", "forward HG phase", "shadows toward camera"],
        cam_origin=C, cam_target=(0.0, 2.3, -5.0), fov=50.0,
        light={"type": "point", "position": L, "intensity": grey(25.0)},
        sigma_t=grey(1.0), scale=0.1, albedo=grey(0.9), phase={"type": "hg", "g": 0.6},
        shapes=shapes)


def light_behind() -> Scene:
    shapes = [floor(16.0, rgb=grey(0.5)),
              box((-8.0, 0.0, -9.0), (8.0, 6.0, -8.8), grey(0.6))]           # back wall
    # A fence of vertical slats behind the camera (outside the view), between it and the light:
    # its sheets of light run forward, away from the camera, converging to the anti-epipole.
    for i in range(17):
        x = -4.0 + 0.5 * i
        shapes.append(box((x - 0.12, 0.0, 5.9), (x + 0.12, 5.0, 6.1), grey(0.6)))
    # Pillars in front of the camera.
    for x in (-2.0, 2.0):
        for z in (0.0, -3.0, -6.0):
            shapes.append(box((x - 0.2, 0.0, z - 0.2), (x + 0.2, 2.6, z + 0.2), grey(0.6)))
    return Scene(
        name="light_behind",
        description="Point light behind the camera (behind the image plane), a slatted fence "
                    "behind the camera outside the view: sheets of light and the shadows of pillars stretch away "
                    "from the camera toward the anti-epipole.",
        stresses=["light behind the camera", "beta -> pi", "shadows pointing away"],
        cam_origin=(0.0, 1.8, 4.0), cam_target=(0.0, 1.4, -4.0), fov=60.0,
        light={"type": "point", "position": (0.4, 2.5, 8.0), "intensity": grey(250.0)},
        sigma_t=grey(1.0), scale=0.15, albedo=grey(0.8), phase={"type": "isotropic"},
        shapes=shapes)


def dense() -> Scene:
    shapes = [floor(10.0, rgb=grey(0.5))]
    # Vertical slats of a fence between the light and the camera, a roof slab with holes above.
    for i in range(9):
        x = -1.6 + 0.4 * i
        shapes.append(box((x - 0.08, 0.0, 0.9), (x + 0.08, 3.2, 1.0), grey(0.6)))
    for i in range(5):
        x = -2.0 + 1.0 * i
        shapes.append(box((x - 0.3, 3.0, -2.0), (x + 0.3, 3.1, 2.0), grey(0.6)))
    return Scene(
        name="dense",
        description="Dense fog (sigma_t * D = 6): point light behind a slatted fence; most light "
                    "is absorbed within a few units, the shafts fade quickly.",
        stresses=["sigma_t * D large", "kernel underflow", "strong attenuation"],
        cam_origin=(0.0, 1.6, 5.0), cam_target=(0.0, 1.6, 0.0), fov=60.0,
        light={"type": "point", "position": (0.3, 2.0, 0.0), "intensity": grey(400.0)},
        sigma_t=grey(1.0), scale=1.2, albedo=grey(0.95), phase={"type": "isotropic"},
        shapes=shapes)


def thin_haze() -> Scene:
    shapes = [floor(12.0, rgb=grey(0.5))]
    # A lattice of slats (pergola) under a spot light pointing down.
    for i in range(8):
        x = -2.1 + 0.6 * i
        shapes.append(box((x - 0.1, 3.5, -2.5), (x + 0.1, 3.6, 2.5), grey(0.6)))
    for i in range(4):
        z = -1.8 + 1.2 * i
        shapes.append(box((-2.5, 3.6, z - 0.1), (2.5, 3.7, z + 0.1), grey(0.6)))
    return Scene(
        name="thin_haze",
        description="Very thin haze (sigma_t * D < 0.1): a spot light pointing down through a "
                    "lattice; the in-scatter is faint relative to the lit floor.",
        stresses=["sigma_t * D small", "in-scatter much dimmer than surfaces", "spot from above"],
        cam_origin=(0.0, 2.0, 8.0), cam_target=(0.0, 1.8, 0.0), fov=55.0,
        light={"type": "spot", "position": (0.0, 5.0, 0.0), "target": (0.0, 0.0, 0.0),
               "up": (0, 0, 1), "cutoff_angle": 35.0, "beam_width": 25.0,
               "intensity": grey(1500.0)},
        sigma_t=grey(1.0), scale=0.01, albedo=grey(0.9), phase={"type": "isotropic"},
        shapes=shapes)


def chromatic_back() -> Scene:
    shapes = [floor(16.0, rgb=(0.55, 0.5, 0.45)),
              box((-8.0, 0.0, -8.2), (8.0, 6.0, -8.0), grey(0.6))]            # back wall
    # Rods parallel to the camera-light axis, in a layer above it and behind the camera (outside
    # the view): every shadow boundary is an epipolar plane, i.e. a line through the
    # anti-epipole in the image.
    L, C = (2.5, 3.2, 8.0), (0.0, 1.7, 4.0)
    D = math.dist(L, C)
    a = _norm(_sub(C, L))
    v = _norm(_cross(a, (0.0, 1.0, 0.0)))       # horizontal, perpendicular to the axis
    u = _cross(v, a)                             # "up", perpendicular to the axis
    if u[1] < 0:
        u = tuple(-x for x in u)
    for k in range(12):
        o = [0.6 * ui + 0.3 * (k - 5.5) * vi for ui, vi in zip(u, v)]
        p0 = tuple(li + 0.4 * ai + oi for li, ai, oi in zip(L, a, o))
        p1 = tuple(li + (D - 0.3) * ai + oi for li, ai, oi in zip(L, a, o))
        shapes.append(cylinder(p0, p1, 0.07, grey(0.6)))
    return Scene(
        name="chromatic_back",
        description="Chromatic fog (sigma_t = (0.5, 0.25, 0.1)) with back-scattering HG g = -0.4; "
                    "the point light is behind and to the right of the camera; rods parallel to the "
                    "camera-light axis cut sheets of light that run away from the camera.",
        stresses=["RGB sigma_t (one table per channel)", "back-scattering HG g < 0", "colour shift",
                  "light behind the camera", "shadow edges along epipolar planes"],
        cam_origin=C, cam_target=(0.0, 1.3, -4.0), fov=60.0,
        light={"type": "point", "position": L, "intensity": grey(400.0)},
        sigma_t=(1.0, 0.5, 0.2), scale=0.5, albedo=(0.9, 0.85, 0.8),
        phase={"type": "hg", "g": -0.4}, shapes=shapes)


def colonnade() -> Scene:
    shapes = [floor(14.0, rgb=grey(0.5))]
    for i in range(7):
        for j in range(7):
            x, z = -3.6 + 1.2 * i, -3.6 + 1.2 * j
            shapes.append(cylinder((x, 0.0, z), (x, 3.5, z), 0.12, grey(0.6)))
    rng = random.Random(7)   # "foliage": small cubes above the light
    for _ in range(60):
        c = (rng.uniform(-4.0, 4.0), rng.uniform(3.0, 4.5), rng.uniform(-4.0, 4.0))
        h = rng.uniform(0.08, 0.2)
        shapes.append(box(tuple(x - h for x in c), tuple(x + h for x in c), (0.35, 0.5, 0.3)))
    return Scene(
        name="colonnade",
        description="A 7 x 7 colonnade of thin columns with a canopy of small cubes above; the "
                    "point light stands between the first two rows, so view rays crossing the "
                    "colonnade cross many shadow wedges (many lit intervals per ray).",
        stresses=["many lit intervals per view ray", "deep min-max traversal", "divergent lanes"],
        cam_origin=(1.8, 2.2, 10.0), cam_target=(0.0, 1.6, 0.0), fov=60.0,
        light={"type": "point", "position": (0.5, 2.2, 2.9), "intensity": grey(40.0)},
        sigma_t=grey(1.0), scale=0.1, albedo=grey(0.9), phase={"type": "isotropic"},
        shapes=shapes)


def open_fog() -> Scene:
    return Scene(
        name="open_fog",
        description="No shape at all: only the fog, the point light (on screen) and the camera. "
                    "Every pixel is sky; the in-scatter has a closed form (Sun et al. 2005).",
        stresses=["analytic closed-form check", "empty scene", "t_max = inf everywhere"],
        cam_origin=(0.0, 0.0, 6.0), cam_target=(0.0, 0.0, 0.0), fov=50.0,
        light={"type": "point", "position": (0.8, 1.2, 0.0), "intensity": grey(20.0)},
        sigma_t=grey(1.0), scale=0.15, albedo=grey(0.8), phase={"type": "isotropic"},
        shapes=[])


def two_lights() -> Scene:
    shapes = [floor(14.0, rgb=grey(0.5)),
              box((-7.0, 0.0, -4.2), (7.0, 6.0, -4.0), grey(0.6))]              # back wall
    # Point light (left, on screen) above a grate of slats along z: sheets fanning downwards.
    y0, y1, pitch, w = 3.0, 3.1, 0.35, 0.06
    for i in range(9):
        x = -3.4 + i * pitch
        shapes.append(box((x - w, y0, -1.6), (x + w, y1, 1.6), grey(0.6)))
    # Spot light (right, off screen) shining down-left through a louvre of horizontal bars
    # along z: tilted sheets that run down to the left and cross the point light's fan.
    for i in range(7):
        y = 1.6 + i * 0.32
        shapes.append(box((2.9, y - 0.05, -1.8), (3.0, y + 0.05, 1.8), grey(0.6)))
    return Scene(
        name="two_lights",
        description="Two lights of different kinds: a point light above a slatted grate (a fan "
                    "of sheets down to the floor) and a spot light shining down-left through a "
                    "louvre of horizontal bars (tilted sheets); the two sets of shafts cross in "
                    "front of the back wall.",
        stresses=["several lights (sum over emitters)", "shafts of two lights crossing",
                  "point and spot together", "light on screen (halo)"],
        cam_origin=(0.0, 2.0, 9.0), cam_target=(0.0, 1.9, 0.0), fov=60.0,
        light=None,
        lights=[{"id": "lamp", "type": "point", "position": (-2.0, 4.3, 0.0),
                 "intensity": grey(50.0)},
                {"id": "spot", "type": "spot", "position": (5.6, 4.4, 0.3),
                 "target": (-1.0, 0.6, 0.0), "cutoff_angle": 30.0, "beam_width": 22.0,
                 "intensity": (700.0, 600.0, 480.0)}],
        sigma_t=grey(1.0), scale=0.12, albedo=grey(0.85), phase={"type": "isotropic"},
        shapes=shapes)


def gobo_spot() -> Scene:
    shapes = [floor(14.0, rgb=grey(0.5)),
              box((-7.0, 0.0, -4.2), (7.0, 6.0, -4.0), grey(0.6))]              # back wall
    return Scene(
        name="gobo_spot",
        description="A spot light with a sharp checkerboard gobo (Mitsuba's procedural "
                    "checkerboard texture, 8 x 8 cells across its uv square, black and white) "
                    "shining down through the fog onto the floor: a grid of square beams with "
                    "hard edges, no occluder at all.",
        stresses=["textured spot (procedural texture)", "hard texture edges as shaft edges",
                  "light texture as a per-light-ray factor"],
        cam_origin=(0.5, 1.8, 8.5), cam_target=(0.0, 1.5, 0.0), fov=55.0,
        light=None,
        lights=[{"id": "gobo", "type": "spot", "position": (0.8, 5.2, -0.6),
                 "target": (-0.2, 0.0, 0.6), "up": (0, 0, 1), "cutoff_angle": 30.0,
                 "beam_width": 26.0, "intensity": grey(900.0),
                 "texture": {"type": "checkerboard", "color0": grey(1.0),
                             "color1": grey(0.0), "scale": (4.0, 4.0)}}],
        sigma_t=grey(1.0), scale=0.12, albedo=grey(0.9), phase={"type": "isotropic"},
        shapes=shapes)


def slide_rows(w: int = 48, h: int = 32):
    """The projector's slide: a window of 3 x 2 panes with hard-edged dark mullions and frame
    (white panes, one amber pane top left, a small notch in the top right pane), so that a
    flipped u or v shows."""
    rows = []
    for y in range(h):
        row = []
        for x in range(w):
            frame = x < 3 or x >= w - 3 or y < 3 or y >= h - 3
            mullion = abs(x - 16) <= 1 or abs(x - 32) <= 1 or abs(y - 16) <= 1
            notch = 38 <= x < 42 and 6 <= y < 10
            if frame or mullion or notch:
                row.append((0, 0, 0))
            elif x < 16 and y < 16:
                row.append((255, 176, 64))
            else:
                row.append((255, 255, 255))
        rows.append(row)
    return rows


def projector_slide() -> Scene:
    shapes = [floor(14.0, rgb=grey(0.5)),
              box((-7.0, 0.0, -4.2), (7.0, 6.0, -4.0), grey(0.6)),             # back wall
              sphere((0.4, 1.9, -1.6), 0.35, grey(0.7))]                        # in the beam
    return Scene(
        name="projector_slide",
        description="A projector throwing a 48 x 32 slide of a window (3 x 2 panes, dark "
                    "mullions, nearest-neighbour filtering: hard edges; one amber pane, one "
                    "notch) through the fog onto the back wall; a sphere in the beam casts a "
                    "shadow shaft.",
        stresses=["projector emitter (perspective mapping, 1 / cos^3 falloff)",
                  "bitmap texture with hard edges", "frustum edges"],
        cam_origin=(3.2, 1.0, 7.5), cam_target=(-0.6, 2.2, -1.5), fov=60.0,
        light=None,
        lights=[{"id": "slide", "type": "projector", "position": (-1.5, 2.6, 3.5),
                 "target": (0.3, 2.2, -4.0), "fov": 42.0, "scale": 150.0,
                 "texture": {"type": "bitmap", "file": "projector_slide.png",
                             "filter_type": "nearest"}}],
        sigma_t=grey(1.0), scale=0.12, albedo=grey(0.9), phase={"type": "isotropic"},
        shapes=shapes, bitmaps={"projector_slide.png": slide_rows()})


def fog_box_inside() -> Scene:
    lo, hi = (-3.0, 0.6, -2.5), (3.0, 4.6, 2.5)
    shapes = [floor(14.0, rgb=grey(0.5)),                                      # 0.6 below
              box((-7.0, 0.0, -4.4), (7.0, 6.5, -4.2), grey(0.6))]              # back wall
    # A grate inside the box, 0.9 below the light, clear of the box's faces by >= 1.
    for i in range(11):
        x = -1.75 + 0.35 * i
        shapes.append(box((x - 0.06, 2.6, -1.5), (x + 0.06, 2.7, 1.5), grey(0.6)))
    return Scene(
        name="fog_box_inside",
        description="Fog bounded by a box (a null-BSDF cube with the homogeneous medium "
                    "inside), seen from outside; the point light inside it above a slatted "
                    "grate: the shafts end at the box's faces, the floor and the back wall "
                    "outside are lit through them (attenuated over the inside part only).",
        stresses=["fog bounded by a null shape", "camera outside the fog (vacuum)",
                  "attenuation over the inside part of each path", "light on screen (halo)"],
        cam_origin=(1.0, 2.4, 9.5), cam_target=(0.0, 2.2, 0.0), fov=55.0,
        light=None,
        lights=[{"id": "lamp", "type": "point", "position": (0.4, 3.6, 0.1),
                 "intensity": grey(30.0)}],
        sigma_t=grey(1.0), scale=0.2, albedo=grey(0.85), phase={"type": "isotropic"},
        shapes=shapes, fog_box=(lo, hi))


def fog_box_window() -> Scene:
    lo, hi = (-3.0, 0.6, -2.5), (3.0, 4.4, 2.5)
    shapes = [floor(14.0, rgb=grey(0.5))]                                       # 0.6 below
    # The wall x in [-4.2, -4.0] (1.0 left of the box's face x = -3), z in [-5, 5], y in
    # [0, 7.5], with a slatted window z in [-1.5, 1.5], y in [2.1, 4.5]: five horizontal slats
    # along z. The spot outside, left of the wall, shines down-right through the window into
    # the box: six sheets of light, all containing the z axis (the camera looks nearly along
    # it, so they converge in the view), enter the box through its face x = -3 and leave it
    # through its bottom and far faces; the floor below the box is lit through them.
    t0, t1, z0, z1, y0, y1, H, Z = -4.2, -4.0, -1.5, 1.5, 2.1, 4.5, 7.5, 5.0
    wall = grey(0.6)
    shapes += [box((t0, 0.0, -Z), (t1, y0, Z), wall),          # below the window
               box((t0, y1, -Z), (t1, H, Z), wall),            # above
               box((t0, y0, -Z), (t1, y1, z0), wall),          # left
               box((t0, y0, z1), (t1, y1, Z), wall)]           # right
    for i in range(5):                                         # slats, pitch 0.4, gaps 0.28
        y = y0 + 0.4 * (i + 1)
        shapes.append(box((t0 + 0.03, y - 0.06, z0), (t1 - 0.03, y + 0.06, z1), wall))
    return Scene(
        name="fog_box_window",
        description="Fog bounded by a box (a null-BSDF cube with the homogeneous medium "
                    "inside), seen from outside; a spot light outside the box, behind a wall, "
                    "shines in through a slatted window: sheets of light enter the box through "
                    "its side face, end at its bottom and far faces and light the floor below "
                    "it (attenuated over the inside part only).",
        stresses=["fog bounded by a null shape", "light outside the fog shining in",
                  "camera outside the fog (vacuum)", "sheets of light cut off by the box",
                  "attenuation over the inside part of each path"],
        cam_origin=(0.5, 1.7, 9.5), cam_target=(-0.3, 2.8, 0.0), fov=55.0,
        light=None,
        lights=[{"id": "spot", "type": "spot", "position": (-7.6, 6.2, 0.3),
                 "target": (-1.0, 1.4, 0.0), "cutoff_angle": 26.0, "beam_width": 20.0,
                 "intensity": grey(900.0)}],
        sigma_t=grey(1.0), scale=0.2, albedo=grey(0.9), phase={"type": "isotropic"},
        shapes=shapes, fog_box=(lo, hi))


def sun_forest() -> Scene:
    lo, hi = (-12.0, -0.6, -12.0), (12.0, 5.5, 12.0)
    shapes = [floor(11.0, rgb=grey(0.45))]                     # 0.6 above the box's bottom
    rng = random.Random(17)
    trunks = []
    while len(trunks) < 16:                                    # apart, none next to the camera
        x, z = rng.uniform(-8.0, 8.0), rng.uniform(-10.0, 4.0)
        if all(math.dist((x, z), t) > 2.0 for t in trunks) and math.dist((x, z), (0.5, 8.0)) > 5:
            trunks.append((x, z))
    for x, z in trunks:
        shapes.append(cylinder((x, 0.0, z), (x, 4.05, z), rng.uniform(0.15, 0.28),   # into the
                               (0.35, 0.28, 0.2)))                     # canopy: no seam
    # the canopy, 1.0 inside the box's sides, 1.25 below its top: two crossed layers of leaf
    # slabs 3.6 wide on a 4.6 pitch; the holes are where the gaps of both layers cross
    leaf = (0.25, 0.4, 0.2)
    for k in range(5):
        c = -9.2 + 4.6 * k
        shapes.append(box((-11.0, 4.0, c - 1.8), (11.0, 4.1, c + 1.8), leaf))      # along x
        shapes.append(box((c - 1.8, 4.15, -11.0), (c + 1.8, 4.25, 11.0), leaf))    # along z
    return Scene(
        name="sun_forest",
        description="Sun through a forest: 16 trunks (cylinders) under a canopy of two crossed "
                    "layers of leaf slabs whose gaps cross in square holes; the camera stands "
                    "inside the fog (a box that holds the whole forest, clear of every surface) "
                    "and faces the sun, whose epipole is on screen behind the canopy: shafts "
                    "through the holes, the trunks' shadows, the bright forest edge where the "
                    "sun comes in under the canopy, forward scattering around the sun.",
        stresses=["directional light (sun)", "epipole on screen", "camera inside a bounded fog",
                  "forward HG around the epipole", "shafts through small holes"],
        cam_origin=(0.5, 1.6, 8.0), cam_target=(1.4, 3.7, -2.0), fov=60.0,
        light=None,
        lights=[{"id": "sun", "type": "directional", "direction": (-0.2195, -0.5299, 0.8191),
                 "irradiance": grey(3.0)}],
        sigma_t=grey(1.0), scale=0.1, albedo=grey(0.9), phase={"type": "hg", "g": 0.5},
        shapes=shapes, fog_box=(lo, hi))


def sun_room() -> Scene:
    X, H, Z, t = 4.0, 3.5, 4.0, 0.2                            # the room's inside, wall thickness
    lo, hi = (-3.4, 0.6, -3.4), (3.4, 2.9, 3.4)                # the fog, 0.6 clear of the walls
    wall = grey(0.7)
    shapes = [floor(X + t, rgb=grey(0.5)),
              box((-X - t, H, -Z - t), (X + t, H + t, Z + t), wall),           # ceiling
              box((X, 0.0, -Z - t), (X + t, H, Z + t), wall),                  # the far walls
              box((-X - t, 0.0, -Z - t), (X + t, H, -Z), wall),
              box((-X - t, 0.0, Z), (X + t, H, Z + t), wall)]
    # the sunny wall x in [-X - t, -X] with two windows, z in [-2.6, -0.6] and [0.6, 2.6],
    # y in [1.0, 2.8], each split by a mullion and a transom
    y0, y1 = 1.0, 2.8
    shapes += [box((-X - t, 0.0, -Z), (-X, y0, Z), wall), box((-X - t, y1, -Z), (-X, H, Z), wall),
               box((-X - t, y0, -Z), (-X, y1, -2.6), wall), box((-X - t, y0, -0.6), (-X, y1, 0.6), wall),
               box((-X - t, y0, 2.6), (-X, y1, Z), wall)]
    for zc in (-1.6, 1.6):
        shapes += [box((-X - t, y0, zc - 0.05), (-X, y1, zc + 0.05), wall),
                   box((-X - t, 1.85, zc - 1.0), (-X, 1.95, zc + 1.0), wall)]
    return Scene(
        name="sun_room",
        description="Sun through the two windows (each with a mullion and a transom) of a room "
                    "whose interior is the fog: a box 0.6 clear of the walls, floor and ceiling; "
                    "the camera inside it looks across the eight beams to the lit patches on "
                    "the floor.",
        stresses=["directional light (sun)", "camera inside a bounded fog",
                  "sun entering the fog inside a room", "sheets of light from window frames"],
        cam_origin=(2.8, 1.9, 2.9), cam_target=(-1.5, 0.9, -0.8), fov=65.0,
        light=None,
        lights=[{"id": "sun", "type": "directional", "direction": (1.0, -0.75, 0.25),
                 "irradiance": grey(4.0)}],
        sigma_t=grey(1.0), scale=0.25, albedo=grey(0.9), phase={"type": "hg", "g": 0.3},
        shapes=shapes, fog_box=(lo, hi))


def sun_behind() -> Scene:
    lo, hi = (-4.0, 0.6, -7.0), (4.0, 3.4, 1.0)
    shapes = [floor(14.0, rgb=grey(0.5))]
    # a pergola 0.5 above the box: slats along z, pitch 0.5, crossed by beams along x, on four
    # posts beside the box (0.55 clear of its side faces)
    y0, y1 = 3.9, 4.0
    for i in range(17):
        x = -4.0 + 0.5 * i
        shapes.append(box((x - 0.07, y0, -7.5), (x + 0.07, y1, 5.0), grey(0.6)))
    for z in (-6.0, -2.5, 1.0, 4.0):
        shapes.append(box((-4.7, y1, z - 0.08), (4.7, y1 + 0.12, z + 0.08), grey(0.6)))
    for x in (-4.65, 4.65):
        for z in (-6.0, 4.0):
            shapes.append(cylinder((x, 0.0, z), (x, y1 + 0.12, z), 0.1, grey(0.6)))
    shapes.append(sphere((1.4, 1.7, -3.0), 0.5, (0.6, 0.45, 0.3)))           # in the fog
    return Scene(
        name="sun_behind",
        description="Sun behind the camera through a pergola of slats above a fog box (camera "
                    "outside it, in vacuum): sheets of light slant forward and down into the "
                    "fog and converge on the anti-epipole, on screen below the view's centre; "
                    "a ball in the fog casts a shadow shaft along them.",
        stresses=["directional light (sun)", "sun behind the camera", "anti-epipole on screen",
                  "camera outside a bounded fog", "sheets of light cut off by the box"],
        cam_origin=(0.0, 2.2, 12.0), cam_target=(0.0, 1.5, -2.0), fov=55.0,
        light=None,
        lights=[{"id": "sun", "type": "directional", "direction": (0.12, -0.45, -1.0),
                 "irradiance": grey(4.0)}],
        sigma_t=grey(1.0), scale=0.2, albedo=grey(0.9), phase={"type": "isotropic"},
        shapes=shapes, fog_box=(lo, hi))


def forward_fog() -> Scene:
    shapes = [floor(12.0, rgb=grey(0.5))]
    # Blinds 1.2 in front of the light: horizontal slats along x, pitch 0.3. The camera-light
    # axis crosses z = -3.8 at y = 2.404, 0.012 above a slat's top edge: that slat's shadow
    # passes 0.1 below the camera (0.01 rad from the light, the width 1 - g of the forward
    # peak), so the halo around the light's image is lit above and cut off below.
    for k in range(-3, 4):
        y = 2.352 + 0.3 * k
        shapes.append(box((-1.6, y - 0.04, -3.825), (1.6, y + 0.04, -3.775), grey(0.6)))
    shapes.append(sphere((-1.0, 1.4, -2.6), 0.3, grey(0.7)))        # a cone of shadow
    return Scene(
        name="forward_fog",
        description="Strongly forward-scattering fog (HG g = 0.99, fog droplets): the camera "
                    "looks toward a point light seen through blinds of horizontal slats 1.2 in "
                    "front of it; the phase peak lights the view rays near the light's image, "
                    "cut by the dark sheets of the slats' shadows; a sphere casts a shadow cone.",
        stresses=["forward HG g = 0.99 (phase peak 0.01 rad wide)", "epipole on screen",
                  "beta -> 0 halo", "shadow sheets through the light's image"],
        cam_origin=(0.3, 1.7, 5.0), cam_target=(0.0, 2.3, -5.0), fov=50.0,
        light={"type": "point", "position": (0.0, 2.5, -5.0), "intensity": grey(25.0)},
        sigma_t=grey(1.0), scale=0.1, albedo=grey(0.9), phase={"type": "hg", "g": 0.99},
        shapes=shapes)


def backward_fog() -> Scene:
    """``light_behind``'s geometry in strongly back-scattering fog: the phase peak (within
    1 - |g| = 0.05 rad of theta = pi) is around the anti-epipole, where the fence's sheets of
    light converge."""
    return replace(
        light_behind(), name="backward_fog",
        description="Strongly back-scattering fog (HG g = -0.95) with the point light behind "
                    "the camera (light_behind's geometry: a slatted fence behind the camera, "
                    "pillars in front): the phase peak glows around the anti-epipole, where "
                    "the sheets of light and the pillars' shadows converge.",
        stresses=["back-scattering HG g = -0.95 (phase peak 0.05 rad wide)",
                  "light behind the camera", "beta -> pi", "shadows pointing away"],
        phase={"type": "hg", "g": -0.95})


SCENES = {f.__name__: f for f in [shafts_point, spot_window, facing_light, light_behind, dense,
                                  thin_haze, chromatic_back, colonnade, open_fog, two_lights,
                                  gobo_spot, projector_slide, fog_box_inside,
                                  fog_box_window, forward_fog, backward_fog, sun_forest,
                                  sun_room, sun_behind]}


def main(argv: list[str]) -> None:
    names = argv or list(SCENES)
    for n in names:
        s = SCENES[n]()
        s.write()
        D = s.D or 0.0                        # the sun: no distance
        print(f"{n:16s} D={D:7.3f}  sigma_t*D={[round(x * D, 3) for x in s.sigma_t_eff]}  "
              f"{'+'.join(lt['type'] for lt in s.all_lights):5s}  epipole={s.epipole()}  "
              f"shapes={len(s.shapes)}")


if __name__ == "__main__":
    main(sys.argv[1:])
