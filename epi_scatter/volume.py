"""Fog bounded by a shape: scene analysis, an occluder scene without the boundary, and the
ray-volume intervals the renderer composes.

Mitsuba bounds a fog with a closed shape of ``null`` BSDF whose ``interior`` is the medium;
volpath switches media where a ray crosses it (leaving along the normal: the exterior medium).
Supported (``bounded_fog``): one closed convex shape (``sphere``, ``cube`` or a closed convex
mesh) with a homogeneous interior, vacuum outside (no exterior medium), and a sensor medium
that volpath would render the same way: the interior when the camera is inside the shape,
none when it is outside. Anything else raises ``SceneError``.

All distances are in world units along unit directions. A ray ``o + t d`` lies inside the
volume for ``t`` in ``[t_in, t_out]`` (``ray_interval``; cube and meshes: clipped by their face
planes ``n . x <= c``, the slab test; sphere: the unit sphere of its ``to_world``). A view ray
from the camera gathers in-scatter over ``[max(start, t_in), min(depth, t_out)]`` and a medium
point at ``t`` is attenuated by ``exp(-sigma_t (t - t_in))`` on the camera side. A light ray
from ``L`` enters the volume at ``r_in`` (``light_entry``, 0 if ``L`` is inside): a medium
point at distance ``r`` from ``L`` on it receives ``exp(-sigma_t (r - r_in))`` of the light.
A surface point is attenuated by ``exp(-sigma_t Interval.length(0, distance))`` on each side.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import drjit as dr
import mitsuba as mi
import numpy as np

from .scene import Medium, SceneError, corners, opaque, read_matrix, read_medium, vec3

TOLERANCE = 1e-5   # convexity, closure and the camera's distance to the boundary, relative


@dataclass(frozen=True)
class FogVolume:
    """The fog volume of a scene: its shape, medium and geometry."""
    shape: mi.Shape
    kind: str               # "sphere", "cube" or "mesh"
    medium: Medium
    camera_inside: bool
    planes: np.ndarray      # (P, 4) cube and mesh: unit outward normal n and c, inside: n.x <= c
    to_world: np.ndarray    # (4, 4) sphere: the transform of the unit sphere

    def margin(self, points) -> np.ndarray:
        """Signed inside test of (N x 3) ``points``: negative inside, 0 on the boundary (the
        largest signed distance to a face plane, world units; sphere: the local radius - 1)."""
        p = np.atleast_2d(np.asarray(points, np.float64))
        if self.kind == "sphere":
            local = (p - self.to_world[:3, 3]) @ np.linalg.inv(self.to_world[:3, :3]).T
            return np.linalg.norm(local, axis=1) - 1.0
        return np.max(p @ self.planes[:, :3].T - self.planes[:, 3], axis=1)

    def distance(self, point) -> float:
        """A lower bound of the distance (world units) from ``point`` to the volume, 0 inside:
        ``margin``, times the smallest singular value of the sphere's transform (an ellipsoid
        ``M x + c``, ``|x| <= 1``)."""
        scale = float(np.linalg.svd(self.to_world[:3, :3])[1][-1]) if self.kind == "sphere" else 1.0
        return max(0.0, float(self.margin(point)[0]) * scale)


@dataclass
class Interval:
    """Per ray, the inside part ``[t_in, t_out]`` of its ``[tmin, tmax]``; empty:
    ``t_in = t_out = inf``."""
    t_in: mi.Float
    t_out: mi.Float

    @property
    def hit(self) -> mi.Bool:
        return self.t_in < self.t_out

    def length(self, a, b) -> mi.Float:
        """Length of the inside part of ``[a, b]``."""
        return dr.maximum(dr.minimum(b, self.t_out) - dr.maximum(a, self.t_in), 0.0)


def _media(sh):
    return sh.interior_medium(), sh.exterior_medium()


def _mesh_planes(sh, source, name) -> tuple[np.ndarray, bool]:
    """Outward face planes (P x 4, unique) of a closed convex mesh (else ``SceneError``),
    and whether its faces are wound outwards (counter-clockwise seen from outside)."""
    v = np.asarray(sh.vertex_positions_buffer(), np.float64).reshape(-1, 3)
    f = np.asarray(sh.faces_buffer(), np.int64).reshape(-1, 3)
    size = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    tol = TOLERANCE * size
    _, weld = np.unique(np.round(v / tol), axis=0, return_inverse=True)   # split seams
    w = weld.ravel()[f]
    edges = np.concatenate([w[:, [0, 1]], w[:, [1, 2]], w[:, [2, 0]]])
    key, rev = edges[:, 0] * len(v) + edges[:, 1], edges[:, 1] * len(v) + edges[:, 0]
    if len(np.unique(key)) != len(key) or not np.array_equal(np.sort(key), np.sort(rev)):
        raise SceneError(f"{source}: {name} bounds a fog but is not a closed mesh "
                         "(every edge shared by two faces of opposite winding)")
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    area = np.linalg.norm(n, axis=1)
    keep = area > tol * size
    n = n[keep] / area[keep, None]
    outwards = np.einsum("ij,ij->", a, np.cross(b, c)) > 0     # 6 x the signed volume
    n = n if outwards else -n
    planes = np.column_stack([n, np.einsum("ij,ij->i", n, a[keep])])
    if np.max(v @ planes[:, :3].T - planes[:, 3]) > tol:
        raise SceneError(f"{source}: {name} bounds a fog but is not convex (a vertex "
                         "lies outside a face plane); supported: one convex volume")
    return np.unique(np.round(planes / [1, 1, 1, size], 6), axis=0) * [1, 1, 1, size], outwards


def bounded_fog(scene: mi.Scene, source: str = "<Scene>") -> FogVolume | None:
    """The scene's fog volume (None when no shape has a medium); ``SceneError`` naming the
    shape for what is not supported (module docstring)."""
    shapes = [sh for sh in scene.shapes() if any(m is not None for m in _media(sh))]
    if not shapes:
        return None
    if len(shapes) > 1:
        ids = ", ".join(sorted(repr(s.id()) for s in shapes))
        raise SceneError(f"{source}: shapes {ids} carry media; supported: one fog volume "
                         "(none nested, no several)")
    sh = shapes[0]
    cls = sh.class_name()
    name = f"shape '{sh.id()}'" if sh.id() else f"the unnamed {cls} shape"
    interior, exterior = _media(sh)
    if sh.bsdf().class_name() != "Null":
        raise SceneError(f"{source}: {name} has a medium and a {sh.bsdf().class_name()} BSDF; "
                         "only a 'null' BSDF bounds a fog (volpath's point and spot lights do "
                         "not shine through another)")
    if interior is None or exterior is not None:
        raise SceneError(f"{source}: {name} has an exterior medium; supported: a fog inside "
                         "the shape (interior medium) and vacuum outside (no exterior medium)")
    medium = read_medium(interior, source, f"the interior medium of {name}")
    if cls == "Sphere":
        kind, planes, outwards = "sphere", np.zeros((0, 4)), True
        to_world = read_matrix(mi.traverse(sh)["to_world"])
    elif sh.is_mesh():
        kind, to_world = "cube" if cls == "Cube" else "mesh", np.eye(4)
        planes, outwards = _mesh_planes(sh, source, name)
    else:
        raise SceneError(f"{source}: {name} is a {cls}; a fog volume must be a closed convex "
                         "'sphere', 'cube' or mesh")
    if outwards == sh.has_flipped_normals():    # Mitsuba's normal points into the shape
        raise SceneError(f"{source}: {name} has inward normals (flip_normals or inward "
                         "winding): its interior medium lies outside it; supported: fog inside")
    sensor = scene.sensors()[0]
    volume = FogVolume(sh, kind, medium, False, planes, to_world)
    margin = float(volume.margin(read_matrix(sensor.world_transform())[:3, 3])[0])
    scale = 1.0 if kind == "sphere" else float(np.linalg.norm(sh.bbox().extents()))
    if abs(margin) <= TOLERANCE * scale:
        raise SceneError(f"{source}: the camera lies on the boundary of {name}; move it inside "
                         "or outside")
    inside = margin < 0
    own = read_medium(sensor.get_medium(), source)
    if inside and not _same(own, medium):
        raise SceneError(f"{source}: the camera is inside {name} but the sensor's medium is "
                         f"{'absent' if own is None else 'another'}: volpath would render "
                         "the camera rays inside it without the fog; give the sensor the "
                         "shape's interior medium")
    if not inside and own is not None:
        raise SceneError(f"{source}: the camera is outside {name} but the sensor has a medium: "
                         "volpath would fill the space outside the shape with it; supported: "
                         "vacuum outside (no sensor medium)")
    return replace(volume, camera_inside=inside)


def _same(a: Medium | None, b: Medium) -> bool:
    return a is not None and all(np.array_equal(x, y) for x, y in
                                 ((a.sigma_t, b.sigma_t), (a.albedo, b.albedo), (a.g, b.g)))


def occluder_scene(scene: mi.Scene, volume: FogVolume) -> mi.Scene:
    """The scene without the volume's null boundary (which Mitsuba's traces would hit)."""
    return scene_copy(scene, scene.sensors()[0], volume.shape)


def scene_copy(scene: mi.Scene, sensor: mi.Sensor, leave_out=None) -> mi.Scene:
    """A scene of ``scene``'s objects with ``sensor`` its only sensor: the shapes (with their
    BSDFs and media) but ``leave_out``, the emitters not attached to a shape and the
    integrator, under their ids (an object without one gets ``_unnamed_<index>``)."""
    objects = [sensor, *(sh for sh in scene.shapes() if sh is not leave_out),
               *(e for e in scene.emitters() if e.get_shape() is None),
               *([scene.integrator()] if scene.integrator() is not None else [])]
    return mi.load_dict({"type": "scene", **{o.id() or f"_unnamed_{i}": o
                                             for i, o in enumerate(objects)}}, optimize=False)


def ray_interval(volume: FogVolume, origin, d: mi.Vector3f, tmin=0.0, tmax=dr.inf
                 ) -> Interval:
    """Inside interval of the rays ``origin + t d`` (``origin``: one point, numpy, or a
    mi.Point3f per ray), within ``[tmin, tmax]``."""
    o = mi.Point3f(origin) if dr.is_array_v(origin) else vec3(origin, mi.Point3f)
    t0, t1 = dr.zeros(mi.Float, dr.width(d)) + tmin, dr.zeros(mi.Float, dr.width(d)) + tmax
    if volume.kind == "sphere":
        t0, t1 = _sphere(volume.to_world, o, d, t0, t1)
    else:
        t0, t1 = _planes(volume.planes, o, d, t0, t1)
    empty = ~(t0 < t1)
    return Interval(dr.select(empty, dr.inf, t0), dr.select(empty, dr.inf, t1))


def _sphere(to_world, o, d, t0, t1):
    """Clip ``[t0, t1]`` to the unit sphere of ``to_world`` (in its local frame, where the ray
    parameter is the same): ``t = t_c -+ sqrt(1 - |o' + t_c d'|^2) / |d'|``."""
    inv = np.linalg.inv(to_world)
    lo = mi.Point3f(*(sum(opaque(inv[r, c]) * o[c] for c in range(3)) + opaque(inv[r, 3])
                      for r in range(3)))
    ld = mi.Vector3f(*(sum(opaque(inv[r, c]) * d[c] for c in range(3)) for r in range(3)))
    a = dr.squared_norm(ld)
    tc = -dr.dot(lo, ld) / a
    h2 = 1.0 - dr.squared_norm(lo + tc * ld)
    h = dr.sqrt(dr.maximum(h2, 0.0) / a)
    miss = h2 < 0
    return dr.select(miss, dr.inf, dr.maximum(t0, tc - h)), dr.minimum(t1, tc + h)


UNROLLED_PLANES = 8   # _planes: volumes with at most this many faces (a cube: 6) unrolled


def _planes(planes, o, d, t0, t1):
    """Clip ``[t0, t1]`` by the half-spaces ``n . (o + t d) <= c``: ``t <= (c - n.o) / n.d``
    where ``n.d > 0``, ``t >=`` it where ``n.d < 0``, empty where ``n.d = 0 < n.o - c``. Up to
    UNROLLED_PLANES faces unrolled (their coefficients opaque scalars), more in a loop."""
    def clip(n, c, t0, t1):
        den, num = dr.dot(n, d), c - dr.dot(n, o)
        t = num / den
        t0 = dr.select(den < 0, dr.maximum(t0, t), dr.select((den == 0) & (num < 0), dr.inf, t0))
        return t0, dr.select(den > 0, dr.minimum(t1, t), t1)

    if len(planes) <= UNROLLED_PLANES:
        for p in np.asarray(planes, np.float32):
            t0, t1 = clip(mi.Vector3f(*(opaque(float(v)) for v in p[:3])), opaque(float(p[3])),
                          t0, t1)
        return t0, t1
    coef = [mi.Float(planes[:, k].astype(np.float32)) for k in range(4)]
    count = opaque(len(planes), mi.UInt32)

    def body(i, t0, t1):
        nx, ny, nz, c = (dr.gather(mi.Float, k, i) for k in coef)
        return i + 1, *clip(mi.Vector3f(nx, ny, nz), c, t0, t1)

    _, t0, t1 = dr.while_loop((dr.zeros(mi.UInt32, dr.width(t0)), t0, t1),
                              lambda i, t0, t1: i < count, body)
    return t0, t1


def exit_length(volume: FogVolume, x: mi.Point3f, axis: np.ndarray) -> mi.Float:
    """Length of the rays ``x + r axis`` (unit ``axis``, one for all) inside the volume from
    points ``x`` inside it (>= 0): cube and meshes ``min (c - n.x) / (n.axis)`` over the face
    planes that ``axis`` leaves through (``n.axis > 0``, unrolled: no loop, no gather); the
    sphere its exit ``t_out``."""
    if volume.kind == "sphere":
        d = dr.zeros(mi.Vector3f, dr.width(x)) + vec3(axis)
        return dr.maximum(_sphere(volume.to_world, x, d, -dr.inf, dr.inf)[1], 0.0)
    out = mi.Float(dr.inf)
    for nx, ny, nz, c in volume.planes:
        cos = float(np.dot((nx, ny, nz), axis))
        if cos > 0:
            out = dr.minimum(out, (float(c) - dr.dot(vec3((nx, ny, nz)), x)) * (1.0 / cos))
    return dr.maximum(out, 0.0)


def light_entry(volume: FogVolume, position, d: mi.Vector3f) -> mi.Float:
    """``r_in``: distance from the light at ``position`` along unit ``d`` to where the light
    ray enters the volume (0 inside, inf where it misses)."""
    return ray_interval(volume, np.asarray(position, np.float64), d).t_in


def fog_segment(volume: FogVolume | None, origin, d: mi.Vector3f, start, depth):
    """``(t0, t1)``: the part of ``[start, depth]`` of the rays ``origin + t d`` inside the
    volume (``[start, depth]`` itself without a volume; ``t0 = t1 = depth`` where a ray
    misses it)."""
    if volume is None:
        return start, depth
    iv = ray_interval(volume, origin, d, start, depth)
    return dr.select(iv.hit, iv.t_in, depth), dr.select(iv.hit, iv.t_out, depth)


@dataclass(frozen=True)
class ShiningIn:
    """A light outside the fog volume, seen from inside it: a medium point at distance ``r``
    on the light ray ``d`` receives ``exp(-sigma_t (r - r_in(d)))`` (``light_entry``), so the
    light ray's weight is the light's times ``exp(sigma_t r_in(d))`` (0 where it misses the
    volume), and the kernel's ``exp(-sigma_t r)`` does the rest. The volume's silhouette is an
    edge of that weight. A grey medium (``sigma_t`` one value): ``check_lights``."""
    light: object
    volume: FogVolume
    sigma_t: float
    weighted = True
    weight_edges = True

    def __getattr__(self, name):      # id, kind, position, intensity, cone, reaches, ...
        return getattr(self.light, name)

    def weight(self, direction: mi.Vector3f):
        r = light_entry(self.volume, self.light.position, direction)
        return dr.select(r < dr.inf, self.light.weight(direction)
                         * dr.exp(opaque(self.sigma_t) * dr.minimum(r, 1e30)), 0.0)

    def key(self) -> tuple:
        return (*self.light.key(), "shining in", id(self.volume.shape), self.sigma_t)

    def passes(self) -> list:
        return [ShiningIn(p, self.volume, self.sigma_t) for p in self.light.passes()]


def seen_from_inside(volume: FogVolume | None, light):
    """``light`` as the fog inside ``volume`` receives it: itself when there is no volume, the
    light is inside it or is the sun (``sun_pass`` follows its rays into the volume), else
    ``ShiningIn``."""
    if volume is None or light.position is None or volume.margin(light.position)[0] <= 0:
        return light
    return ShiningIn(light, volume, float(volume.medium.sigma_t[0]))


MAX_SHINING_IN = 60.0   # sigma_t r_in above which exp(sigma_t r_in) leaves float32's range


def check_lights(volume: FogVolume | None, lights, source: str, fog: bool = True) -> None:
    """Refuse a light outside a fog volume of chromatic ``sigma_t`` (its per-channel
    attenuation into the volume is not one weight per light ray), or so far outside that the
    weight ``exp(sigma_t r_in)`` (``ShiningIn``) may exceed ``exp(MAX_SHINING_IN)``; and the
    sun in a fog without a bound (volpath would attenuate it over a distance that depends on
    the scene's size, ``2 max(R, |p - c|)``)."""
    for light in lights:
        if light.position is None and volume is None and fog:
            raise SceneError(
                f"{source}: emitter '{light.id}' is a directional light (the sun) and the fog "
                "fills the whole scene (the sensor's medium): the sun would be extinguished "
                "at infinity. Bound the fog: put the medium in the 'interior' of a closed "
                "convex shape (cube, sphere or convex mesh) with a 'null' BSDF, clear of the "
                "surfaces, and reference it from the sensor when the camera is inside")
    if volume is None:
        return
    box = corners(volume.shape.bbox())
    for light in lights:
        if light.position is None or volume.margin(light.position)[0] <= 0:
            continue
        if not volume.medium.grey:
            raise SceneError(f"{source}: emitter '{light.id}' lies outside the fog volume, "
                             f"whose sigma_t {volume.medium.sigma_t} is chromatic; supported: "
                             "lights inside a chromatic fog volume, or a grey one")
        depth = float(volume.medium.sigma_t[0] * np.linalg.norm(box - light.position,
                                                                 axis=1).max())
        if depth > MAX_SHINING_IN:
            raise SceneError(f"{source}: emitter '{light.id}': sigma_t x its distance to the "
                             f"far side of the fog volume is {depth:.3g} (> {MAX_SHINING_IN:g}: "
                             "the factor exp(sigma_t r_in) that undoes the kernel's attenuation "
                             "outside the volume leaves float32's range); move it closer")
