"""Fog bounded by a shape (epi_scatter/volume.py): scene analysis and its refusals, the occluder
scene without the null boundary, and the ray-volume intervals against numpy brute force
(sampling along the ray with an inside test of the known geometry)."""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from conftest import camera_dict, diffuse, floor_dict, medium_dict, point_light, to_np, to_vec3
from epi_scatter.scene import SceneError
from epi_scatter.volume import bounded_fog, light_entry, occluder_scene, ray_interval

T = mi.ScalarTransform4f
NULL = {"type": "null"}
BOX_T = T().translate([0.3, 0.5, -0.2]).rotate([1, 1, 0], 30).scale([2.0, 1.0, 1.5])
SPHERE = {"type": "sphere", "center": [0.2, 0.4, -0.3], "radius": 1.7, "bsdf": NULL}
OCTAHEDRON = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
OCT_FACES = [(0, 2, 4), (2, 1, 4), (1, 3, 4), (3, 0, 4), (2, 0, 5), (1, 2, 5), (3, 1, 5), (0, 3, 5)]
OCT_SCALE, OCT_CENTRE = 1.8, np.array([0.1, 0.2, 0.0])


def fog():
    return medium_dict(sigma_t=0.4, albedo=0.9)


def box(**over):
    return {"type": "cube", "bsdf": NULL, "interior": fog(), "to_world": BOX_T, **over}


def obj(tmp_path, vertices, faces, name="mesh"):
    path = tmp_path / f"{name}.obj"
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in vertices)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces))
    return {"type": "obj", "filename": str(path), "bsdf": NULL, "interior": fog()}


def octahedron(tmp_path):
    return obj(tmp_path, OCTAHEDRON * OCT_SCALE + OCT_CENTRE, OCT_FACES, "octahedron")


def load(volume=None, cam_at=(0, 1, 8), sensor_medium=False, **shapes):
    cam = camera_dict(cam_at, (0, 0, 0), width=16, height=12, medium=False)
    if sensor_medium:
        cam["medium"] = fog()
    d = {"type": "scene", "camera": cam, "light": point_light((0.5, 3, 1)),
         "floor": floor_dict(y=-3), **shapes}
    if volume is not None:
        d["volume"] = volume
    return mi.load_dict(d, optimize=False)


# ------------------------------------------------------------------------------------------
# Scene analysis
# ------------------------------------------------------------------------------------------
def test_no_medium_on_a_shape_is_none():
    assert bounded_fog(load(sensor_medium=True)) is None


def test_reads_cube_sphere_and_mesh(tmp_path):
    v = bounded_fog(load(box()))
    assert (v.kind, v.camera_inside, v.shape.id()) == ("cube", False, "volume")
    np.testing.assert_allclose(v.medium.sigma_t, 0.4, rtol=1e-6)
    assert len(v.planes) == 6
    s = bounded_fog(load(dict(SPHERE, interior=fog())))
    assert s.kind == "sphere"
    np.testing.assert_allclose(s.to_world[:3, 3], SPHERE["center"], atol=1e-6)
    m = bounded_fog(load(octahedron(tmp_path)))
    assert m.kind == "mesh" and len(m.planes) == 8


def test_camera_inside_needs_the_sensor_to_hold_the_fog():
    """Inside: the sensor's medium must be the interior (volpath renders camera rays with the
    sensor's medium up to the boundary); outside: none (else fog fills the outside)."""
    v = bounded_fog(load(box(), cam_at=(0.3, 0.5, -0.2), sensor_medium=True))
    assert v.camera_inside
    with pytest.raises(SceneError, match="camera is inside shape 'volume' but the sensor's "
                                         "medium is absent: volpath would render"):
        bounded_fog(load(box(), cam_at=(0.3, 0.5, -0.2)))
    other = dict(fog(), sigma_t=0.5)
    with pytest.raises(SceneError, match="sensor's medium is another"):
        bounded_fog(load(dict(box(), interior=other), cam_at=(0.3, 0.5, -0.2),
                         sensor_medium=True))
    with pytest.raises(SceneError, match="camera is outside shape 'volume' but the sensor has "
                                         "a medium"):
        bounded_fog(load(box(), sensor_medium=True))


@pytest.mark.parametrize("shapes, message", [
    ({"volume": box(bsdf=diffuse())}, "shape 'volume' has a medium and a SmoothDiffuse BSDF; "
                                      "only a 'null' BSDF bounds a fog"),
    ({"volume": box(bsdf={"type": "dielectric"})}, "SmoothDielectric BSDF"),
    ({"volume": box(), "inner": dict(SPHERE, radius=0.3, interior=fog())},
     "shapes 'inner', 'volume' carry media; supported: one fog volume"),
    ({"volume": box(exterior=fog())}, "shape 'volume' has an exterior medium; supported: a fog "
                                      "inside"),
    ({"volume": {"type": "cube", "bsdf": NULL, "exterior": fog()}}, "has an exterior medium"),
    ({"volume": box(interior={"type": "heterogeneous", "sigma_t": {
        "type": "gridvolume", "grid": mi.VolumeGrid(np.ones((2, 2, 2, 1), np.float32))}})},
     "the interior medium of shape 'volume' is heterogeneous"),
    ({"volume": dict(floor_dict(y=1), bsdf=NULL, interior=fog())},
     "shape 'volume' bounds a fog but is not a closed mesh"),
    ({"volume": {"type": "cylinder", "bsdf": NULL, "interior": fog()}},
     "shape 'volume' is a Cylinder; a fog volume must be a closed convex 'sphere', 'cube' or mesh"),
    ({"volume": box(flip_normals=True)}, "shape 'volume' has inward normals"),
    ({"volume": dict(SPHERE, flip_normals=True, interior=fog())}, "has inward normals"),
])
def test_unsupported_volumes_refused_by_name(shapes, message):
    with pytest.raises(SceneError, match=message):
        bounded_fog(load(**shapes))


def test_open_or_non_convex_mesh_refused(tmp_path):
    with pytest.raises(SceneError, match="shape 'volume' bounds a fog but is not a closed mesh"):
        bounded_fog(load(obj(tmp_path, OCTAHEDRON, OCT_FACES[:-1])))
    dented = OCTAHEDRON.copy()
    dented[4] = [0, 0, -0.5]     # the top vertex pushed below the equator: closed, not convex
    with pytest.raises(SceneError, match="shape 'volume' bounds a fog but is not convex"):
        bounded_fog(load(obj(tmp_path, dented, OCT_FACES)))


@pytest.mark.parametrize("which", ["cube", "cube flipped", "sphere", "sphere flipped",
                                   "mesh", "mesh wound inwards", "mesh inwards, flipped"])
def test_inward_normals_refused_as_mitsuba_orients_them(which, tmp_path):
    """Refused exactly where Mitsuba's normal, met from inside, points inwards (its interior
    medium then lies outside the shape)."""
    faces = [f[::-1] for f in OCT_FACES] if "inwards" in which else OCT_FACES
    shape = {"cube": box(), "sphere": dict(SPHERE, interior=fog()),
             "mesh": obj(tmp_path, OCTAHEDRON * OCT_SCALE + OCT_CENTRE, faces)}[which.split()[0]]
    if "flipped" in which:
        shape["flip_normals"] = True
    scene = load(shape)
    centre = {"cube": [0.3, 0.5, -0.2], "sphere": SPHERE["center"], "mesh": OCT_CENTRE}
    ray = mi.Ray3f(mi.Point3f(*map(float, centre[which.split()[0]])), mi.Vector3f(0.6, 0, 0.8))
    si = scene.ray_intersect(ray)
    assert si.shape[0].id() == "volume"
    inward = dr.dot(si.n, ray.d)[0] < 0
    assert inward == (which in ("cube flipped", "sphere flipped", "mesh wound inwards"))
    if inward:
        with pytest.raises(SceneError, match="shape 'volume' has inward normals"):
            bounded_fog(scene)
    else:
        assert bounded_fog(scene).kind == which.split()[0]


def test_unnamed_xml_objects_kept_in_the_occluder_scene():
    scene = mi.load_string("""<scene version="3.0.0">
        <sensor type="perspective"><transform name="to_world"><translate value="0,0,5"/></transform>
            <film type="hdrfilm"><integer name="width" value="4"/><integer name="height" value="4"/></film>
        </sensor>
        <emitter type="point"><point name="position" value="0,3,0"/></emitter>
        <shape type="sphere"><bsdf type="diffuse"/></shape> <shape type="rectangle"/>
        <shape type="cube"><bsdf type="null"/><medium type="homogeneous" name="interior"/></shape>
        </scene>""", optimize=False)
    occ = occluder_scene(scene, bounded_fog(scene))
    assert sorted(s.class_name() for s in occ.shapes()) == ["Rectangle", "Sphere"]
    assert len(occ.emitters()) == 1 and len(occ.sensors()) == 1


def volpath(cam_at, sensor_medium, albedo=0.9):
    """volpath (max_depth 2) of a wall behind a null fog cube of half-size 2, the light inside."""
    medium = {"type": "homogeneous", "sigma_t": 0.8, "albedo": albedo}
    cam = camera_dict(cam_at, (0, 0, -5), width=8, height=8, medium=False)
    if sensor_medium:
        cam["medium"] = {"type": "ref", "id": "fog"}
    d = {"type": "scene", "fog": medium, "camera": cam, "light": point_light((0, 1, 0), 5),
         "box": {"type": "cube", "bsdf": NULL, "interior": {"type": "ref", "id": "fog"},
                 "to_world": T().scale(2)},
         "wall": {"type": "rectangle", "bsdf": diffuse(), "to_world": T().translate([0, 0, -4])
                  .scale(6)}}
    return np.array(mi.render(mi.load_dict(d, optimize=False), spp=64,
                              integrator=mi.load_dict({"type": "volpath", "max_depth": 2})))


@pytest.mark.slow    # a fact of volpath's (12 s), not of the code here: the suite's 5 minutes
def test_volpath_takes_the_camera_medium_from_the_sensor():
    """Why the sensor's medium must be the interior inside and absent outside: inside without
    it, volpath gathers no in-scatter (the albedo changes nothing) though light is still
    attenuated by the fog; outside with it, volpath fills the outside with fog too."""
    inside = (0, 0, 1)
    np.testing.assert_array_equal(volpath(inside, False), volpath(inside, False, albedo=0.0))
    assert volpath(inside, True).mean() > 5 * volpath(inside, True, albedo=0.0).mean()
    assert volpath((0, 0, 6), True).mean() < 0.2 * volpath((0, 0, 6), False).mean()


def test_camera_on_the_boundary_refused():
    with pytest.raises(SceneError, match="camera lies on the boundary of shape 'volume'"):
        bounded_fog(load(dict(SPHERE, interior=fog()), cam_at=(0.2, 2.1, -0.3)))


# ------------------------------------------------------------------------------------------
# Occluder scene
# ------------------------------------------------------------------------------------------
def trace_skipping(scene, skip, o, d, crossings=3):
    """numpy brute force: first hit distance and shape id of rays in ``scene``, stepping
    through the shape ``skip`` (at most ``crossings`` times)."""
    t = np.zeros(len(d))
    ids = np.full(len(d), "", dtype=object)
    todo = np.ones(len(d), bool)
    origin = np.array(o, np.float64)
    for _ in range(crossings + 1):
        si = scene.ray_intersect(mi.Ray3f(to_vec3(origin, mi.Point3f), to_vec3(d)))
        hit = to_np(si.is_valid()) > 0
        st = np.where(hit, to_np(si.t), np.inf)
        names = np.array([s.id() if s is not None else "" for s in si.shape], dtype=object)
        passing = todo & (names == skip.id())
        done = todo & ~passing
        t[done] += st[done]
        ids[done] = names[done]
        todo = passing
        t[todo] += st[todo] + 1e-4
        origin[todo] += (st[todo] + 1e-4)[:, None] * d[todo]
        if not todo.any():
            break
    return t, ids


def test_occluder_scene_drops_only_the_null_boundary(rng):
    scene = load(box(), ball={"type": "sphere", "center": [0.5, 0, 0], "radius": 0.6,
                              "bsdf": diffuse(0.3)})
    vol = bounded_fog(scene)
    occ = occluder_scene(scene, vol)
    assert sorted(s.id() for s in occ.shapes()) == ["ball", "floor"]
    assert [e.class_name() for e in occ.emitters()] == ["PointLight"]
    assert occ.sensors()[0] is scene.sensors()[0] and tuple(occ.sensors()[0].film().size()) \
        == (16, 12)
    assert {s.id(): s.bsdf().class_name() for s in occ.shapes()} == \
        {"ball": "SmoothDiffuse", "floor": "SmoothDiffuse"}
    o = rng.uniform(-4, 4, (2000, 3))
    d = rng.uniform(-1, 1, (2000, 3)) + [0.5, 0, 0] - o        # towards the ball
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t_ref, id_ref = trace_skipping(scene, vol.shape, o, d)
    si = occ.ray_intersect(mi.Ray3f(to_vec3(o, mi.Point3f), to_vec3(d)))
    t = np.where(to_np(si.is_valid()) > 0, to_np(si.t), np.inf)
    ids = np.array([s.id() if s is not None else "" for s in si.shape], dtype=object)
    assert np.mean(ids == id_ref) > 0.999 and np.count_nonzero(id_ref == "ball") > 100
    same = ids == id_ref
    np.testing.assert_allclose(t[same], t_ref[same], rtol=1e-4, atol=1e-3)


def test_camera_and_shadow_rays_ignore_the_boundary():
    """A camera ray through the box hits the floor; a shadow ray from the floor to the light
    through the box is unoccluded, as if the box were absent."""
    scene = load(box())
    occ = occluder_scene(scene, bounded_fog(scene))
    down = mi.Ray3f(mi.Point3f(0.3, 4, -0.2), mi.Vector3f(0, -1, 0))
    assert scene.ray_intersect(down).shape[0].id() == "volume"
    assert occ.ray_intersect(down).shape[0].id() == "floor"
    assert occ.ray_intersect(down).t[0] == pytest.approx(7, rel=1e-5)
    floor_point = mi.Point3f(0.4, -2.999, 0.8)
    shadow = mi.Ray3f(floor_point, dr.normalize(mi.Point3f(0.5, 3, 1) - floor_point))
    shadow.maxt = dr.norm(mi.Point3f(0.5, 3, 1) - floor_point) * (1 - 1e-4)
    assert bool(scene.ray_test(shadow)[0]) and not bool(occ.ray_test(shadow)[0])


# ------------------------------------------------------------------------------------------
# Intervals against brute force
# ------------------------------------------------------------------------------------------
def inside_box(p):
    m = np.array(BOX_T.matrix, np.float64).reshape(4, 4)
    local = (p - m[:3, 3]) @ np.linalg.inv(m[:3, :3]).T
    return np.all(np.abs(local) <= 1, axis=-1)


def inside_sphere(p):
    return np.linalg.norm(p - np.array(SPHERE["center"]), axis=-1) <= SPHERE["radius"]


def inside_octahedron(p):
    return np.abs(p - OCT_CENTRE).sum(axis=-1) <= OCT_SCALE


def brute_interval(inside, o, d, tmin, tmax, n=3000):
    """First and last inside sample of ``n`` along each ray's ``[tmin, tmax]``; the step."""
    s = np.linspace(0, 1, n)
    t = tmin[:, None] + s[None, :] * (tmax - tmin)[:, None]
    ins = inside(o[:, None, :] + t[..., None] * d[:, None, :])
    any_in = ins.any(axis=1)
    first = np.where(any_in, t[np.arange(len(o)), np.argmax(ins, axis=1)], np.inf)
    last = np.where(any_in, t[np.arange(len(o)), n - 1 - np.argmax(ins[:, ::-1], axis=1)],
                    np.inf)
    return first, last, (tmax - tmin) / (n - 1)


@pytest.fixture
def rays(rng):
    n = 1500
    o = rng.uniform(-5, 5, (n, 3))
    o[: n // 4] *= 0.1                       # some start inside
    target = rng.uniform(-1.5, 1.5, (n, 3))
    d = np.where(rng.uniform(size=(n, 1)) < 0.7, target - o, rng.normal(size=(n, 3)))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tmin = np.where(rng.uniform(size=n) < 0.3, rng.uniform(0, 3, n), 0.0)
    tmax = tmin + np.where(rng.uniform(size=n) < 0.3, rng.uniform(0.5, 4, n), 12.0)
    return o, d, tmin, tmax


@pytest.mark.parametrize("which", ["cube", "sphere", "mesh"])
def test_ray_interval_matches_brute_force(which, rays, tmp_path):
    volume, inside = {"cube": (box(), inside_box),
                      "sphere": (dict(SPHERE, interior=fog()), inside_sphere),
                      "mesh": (octahedron(tmp_path), inside_octahedron)}[which]
    vol = bounded_fog(load(volume))
    o, d, tmin, tmax = rays
    iv = ray_interval(vol, to_vec3(o, mi.Point3f), to_vec3(d), mi.Float(tmin.astype(np.float32)),
                      mi.Float(tmax.astype(np.float32)))
    t_in, t_out = to_np(iv.t_in), to_np(iv.t_out)
    first, last, step = brute_interval(inside, o, d, tmin, tmax)
    hit = np.isfinite(first)
    clear = ~hit | (np.where(hit, last, 0) - np.where(hit, first, 0) > 3 * step)  # no grazing
    assert np.count_nonzero(hit & clear) > 250 and np.count_nonzero(~hit) > 150
    np.testing.assert_array_equal((to_np(iv.hit) > 0)[clear], hit[clear])
    both = clear & hit
    np.testing.assert_allclose(t_in[both], first[both], atol=1.01 * step[both].max() + 1e-4)
    np.testing.assert_allclose(t_out[both], last[both], atol=1.01 * step[both].max() + 1e-4)
    assert np.all(np.isinf(t_in[~iv.hit.numpy()])) and np.all(np.isinf(t_out[~iv.hit.numpy()]))
    starts_inside = inside(o + tmin[:, None] * d) & clear
    np.testing.assert_allclose(t_in[starts_inside], tmin[starts_inside], atol=1e-5)


def test_interval_length_is_the_inside_length(rays):
    """``Interval.length(a, b)``: the inside part of ``[a, b]`` (numpy: count inside samples)."""
    vol = bounded_fog(load(box()))
    o, d, _, _ = rays
    iv = ray_interval(vol, to_vec3(o, mi.Point3f), to_vec3(d))
    a, b = 1.0, mi.Float(np.full(len(o), 6.0, np.float32))
    n = 3000
    t = np.linspace(1, 6, n)
    ref = inside_box(o[:, None, :] + t[None, :, None] * d[:, None, :]).mean(axis=1) * 5
    np.testing.assert_allclose(to_np(iv.length(a, b)), ref, atol=5 * 5 / n + 1e-4)


@pytest.mark.parametrize("light", [(0.3, 0.5, -0.2), (0.5, 4.0, 1.0)])
def test_light_entry_and_light_attenuation(light, rng):
    """``r_in``: 0 for a light inside, the entry distance from outside, inf on a miss; the
    light-side attenuation ``exp(-sigma_t (r - r_in))`` of points inside equals exp(-sigma_t
    times the inside length of the light ray up to them), as brute force integrates it."""
    vol = bounded_fog(load(box()))
    L = np.array(light)
    target = rng.uniform(-3, 3, (1500, 3)) + [0.3, 0.5, -0.2]
    d = target - L
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r_in = to_np(light_entry(vol, L, to_vec3(d)))
    o = np.broadcast_to(L, d.shape)
    first, _, step = brute_interval(inside_box, o, d, np.zeros(len(d)), np.full(len(d), 12.0))
    if inside_box(L):
        np.testing.assert_array_equal(r_in, 0.0)
    else:
        clear = np.isfinite(first) == np.isfinite(r_in)
        assert np.mean(clear) > 0.995 and np.isinf(r_in).any() and np.isfinite(r_in).any()
        fin = np.isfinite(first) & clear
        np.testing.assert_allclose(r_in[fin], first[fin], atol=1.01 * step[0] + 1e-4)
    # points inside the box along each light ray, at distance r
    r = np.linalg.norm(target - L, axis=1)
    sel = inside_box(target) & np.isfinite(r_in)
    sigma = float(vol.medium.sigma_t[0])
    s = np.linspace(0, 1, 3000)
    pts = L + (s[None, :, None] * r[sel, None, None]) * d[sel, None, :]
    inside_len = inside_box(pts).mean(axis=1) * r[sel]
    np.testing.assert_allclose(np.exp(-sigma * (r[sel] - r_in[sel])), np.exp(-sigma * inside_len),
                               rtol=2e-3)
