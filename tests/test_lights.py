"""epi_scatter.lights: reading each kind, unique ids, the weight per light ray against its numpy
twin, and the cone-meets-hull test against brute-force sampling of the hull."""
import math

import numpy as np
import pytest

from conftest import camera_dict, point_light, scene_dict, setup_of, spot_light, to_np, to_vec3
from epi_scatter.lights import PointLight, SpotLight, light_ids
from epi_scatter.lights.cone import cone_meets_hull
from epi_scatter.scene import SceneError, load_scene


def _spot_setup():
    return setup_of(scene_dict(camera_dict((0, 1.5, 4), (0, 0, 0)),
                               spot_light((1.5, 3.0, 1.0), (0.0, 0.0, -0.3), 40.0, cutoff=35.0,
                                          beam=20.0)))


def test_spot_weight_matches_light_falloff(rng):
    light = _spot_setup().light
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:2000] = light.axis + 0.4 * d[:2000]         # many inside the cone and its ramp
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    w = to_np(light.weight(to_vec3(d)))
    ref = light.falloff(d @ light.axis)
    assert np.any((ref > 0) & (ref < 1)) and np.any(ref == 1) and np.any(ref == 0)
    np.testing.assert_allclose(w, ref, atol=2e-4)
    point = PointLight("p", np.zeros(3), np.ones(3))
    assert float(to_np(point.weight(to_vec3(d)))[0]) == 1.0 and not point.weighted


def test_several_lights_in_scene_order_with_ids():
    d = scene_dict(camera_dict((0, 1.5, 4), (0, 0, 0)), point_light((1, 2, 3), 4.0),
                   lamp=spot_light((0, 3, 0), (0, 0, 0)), other=point_light((0, 5, 0), 2.0))
    s = load_scene(d)
    assert [(lt.id, lt.kind) for lt in s.lights] == [("light", "point"), ("lamp", "spot"),
                                                     ("other", "point")]
    assert isinstance(s.lights[1], SpotLight)
    with pytest.raises(SceneError, match="3 lights; use SceneSetup.lights"):
        s.light


class _Emitter:
    def __init__(self, name, cls="PointLight"):
        self.name, self.cls = name, cls

    def id(self):
        return self.name

    def class_name(self):
        return self.cls


def test_light_ids_are_unique():
    ems = [_Emitter("a"), _Emitter(""), _Emitter("a", "SpotLight"), _Emitter("b")]
    assert light_ids(ems) == ["a", "point1", "spot2", "b"]


def _hull_samples(rng, vertices, n):
    """Random convex combinations of the vertices (Dirichlet weights, some near the faces)."""
    w = rng.dirichlet(np.full(len(vertices), 0.3), size=n)
    return w @ vertices


def _cone_holds(apex, axis, half, pts):
    d = pts - apex
    cos = d @ axis / np.linalg.norm(d, axis=1)
    return cos >= math.cos(half)


def test_cone_meets_hull_vs_sampling(rng):
    """Where sampled hull points lie in the cone, the test says it meets; where it says it
    meets, samples lie in a cone 0.1 rad wider (it is not blindly conservative); both answers
    occur."""
    met = missed = 0
    for _ in range(300):
        verts = rng.normal(size=(5, 3)) * rng.uniform(0.2, 2.0) + rng.normal(size=3) * 3
        apex = rng.normal(size=3) * 3
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        half = rng.uniform(0.05, 1.2)
        pts = np.vstack([verts, _hull_samples(rng, verts, 4000)])
        meets = cone_meets_hull(apex, axis, half, verts)
        if np.any(_cone_holds(apex, axis, half, pts)):
            assert meets
        if meets:
            assert np.any(_cone_holds(apex, axis, half + 0.1, pts))
        met += meets
        missed += not meets
    assert met > 30 and missed > 30


def test_cone_meets_hull_apex_inside_and_axis_through():
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    assert cone_meets_hull(np.zeros(3), np.array([0, 0, 1.0]), 0.01, cube)  # apex inside
    far = cube + [0, 0, 10]
    assert cone_meets_hull(np.zeros(3), np.array([0, 0, 1.0]), 0.01, far)   # axis through
    assert not cone_meets_hull(np.zeros(3), np.array([0, 0, -1.0]), 1.0, far)
    # a thin cone passing between two vertices through a face's interior
    quad = np.array([[-1, -1, 5], [1, -1, 5], [1, 1, 5], [-1, 1, 5]], float)
    assert cone_meets_hull(np.zeros(3), np.array([0, 0, 1.0]), 1e-4, quad)


def _textured(emitter):
    return load_scene(scene_dict(camera_dict((0, 1.5, 4), (0, 0, 0)), emitter)).light


def _local_dirs(rng, light, n=3000, spread=0.5):
    """Unit directions around the light's axis (world), and their local (x, y, z)."""
    m = light.emitter.world_transform().matrix.numpy().reshape(-1, 4, 4)[0][:3, :3]
    frame = m / np.linalg.norm(m, axis=0)
    local = np.column_stack([rng.normal(0, spread, (n, 2)), np.ones(n)])
    local /= np.linalg.norm(local, axis=1, keepdims=True)
    return local @ frame.T, local


def test_textured_spot_weight_is_intensity_falloff_texture(rng):
    """A spot with a texture: I(d) = I * falloff * T(uv), uv = 0.5 + 0.5 (x, y) / (z tan
    cutoff) in the light's frame (the texture evaluated by Mitsuba at that uv)."""
    import mitsuba as mi
    T = mi.ScalarTransform4f
    em = dict(spot_light((0, 3, 0), (0, 0, 0), 40.0, cutoff=30.0, beam=20.0, up=(0, 0, 1)),
              texture={"type": "checkerboard", "to_uv": T().scale([4, 4, 1])})
    light = _textured(em)
    assert light.kind == "spot" and light.grey and len(light.passes()) == 1
    assert light.half_angle == pytest.approx(math.radians(30), abs=2 * math.pi / 256)
    d, local = _local_dirs(rng, light)
    w = to_np(light.weight(to_vec3(d)))
    spot = SpotLight("s", light.position, np.full(3, 40.0), light.axis, math.radians(30),
                     math.radians(20))
    uv = 0.5 + 0.5 * local[:, :2] / (local[:, 2:] * math.tan(math.radians(30)))
    tex = mi.load_dict({"type": "checkerboard", "to_uv": T().scale([4, 4, 1])})
    si = mi.SurfaceInteraction3f()
    si.uv = mi.Point2f(*(mi.Float(c) for c in uv.T.astype(np.float32)))
    t = to_np(mi.Color3f(tex.eval(si)))
    want = 40.0 * spot.falloff(local[:, 2])[:, None] * t
    inside = np.abs(((uv * 4) % 1) - 0.5).min(axis=1) < 0.49       # away from the edges
    np.testing.assert_allclose(w[inside], want[inside], rtol=2e-3, atol=1e-5)


def test_snap_vs_numpy_rounding(rng):
    """``snap`` against numpy: x = m 2^e (m in [0.5, 1)) becomes round-half-up(m 2^13) 2^-13
    2^e, SNAP_BITS = 12 mantissa bits and the implicit one; Float and Color3f alike."""
    import mitsuba as mi

    from epi_scatter.lights.textured import SNAP_BITS, snap
    x = np.concatenate([rng.uniform(0, 2, 3000), 10.0 ** rng.uniform(-6, 6, 3000),
                        [0.0, 1.0, 900.0, 2.0 ** -20, np.nextafter(np.float32(2), 0),
                         1 + 2.0 ** -13, 1 + 3 * 2.0 ** -14]]).astype(np.float32)
    m, e = np.frexp(x.astype(np.float64))
    want = np.ldexp(np.floor(m * 2.0 ** (SNAP_BITS + 1) + 0.5) * 2.0 ** -(SNAP_BITS + 1), e)
    got = to_np(snap(mi.Float(x)))
    np.testing.assert_array_equal(got, want.astype(np.float32))
    assert np.all(np.abs(got - x) <= 2.0 ** -(SNAP_BITS + 1) * x)
    c = rng.uniform(0, 50, (500, 3)).astype(np.float32)
    np.testing.assert_array_equal(to_np(snap(mi.Color3f(*(mi.Float(v) for v in c.T)))),
                                  to_np(snap(mi.Float(c.T.ravel()))).reshape(3, -1).T)


def test_textured_weight_is_one_value_per_texel(rng):
    """Light rays through one checker cell inside the beam width: Mitsuba's spec at L + d
    differs between them in its last bits (the rounded L + d); the light's weight is one
    value there, within 2^-13 of each of them."""
    import mitsuba as mi
    T = mi.ScalarTransform4f
    light = _textured(dict(spot_light((0.3, 5.2, -0.6), (0, 0, 0), 900.0, cutoff=30.0,
                                      beam=26.0, up=(0, 0, 1)),
                           texture={"type": "checkerboard", "to_uv": T().scale([4, 4, 1])}))
    m = light.emitter.world_transform().matrix.numpy().reshape(-1, 4, 4)[0][:3, :3]
    frame = m / np.linalg.norm(m, axis=0)
    t = math.tan(math.radians(30))
    for cell in ((0.5625, 0.5625), (0.4375, 0.5625), (0.6875, 0.3125)):   # cell centres
        uv = np.asarray(cell) + rng.uniform(-0.06, 0.06, (2000, 2))   # within the 1/8 cell
        local = np.column_stack([(2 * uv - 1) * t, np.ones(len(uv))])
        local /= np.linalg.norm(local, axis=1, keepdims=True)
        d = local @ frame.T
        w = to_np(light.weight(to_vec3(d)))
        it = mi.Interaction3f()
        it.p = mi.Point3f(*(mi.Float((light.position[k] + d[:, k]).astype(np.float32))
                            for k in range(3)))
        raw = to_np(mi.Color3f(light.emitter.sample_direction(it, mi.Point2f(0.5), True)[1]))
        assert np.unique(w[:, 0]).size == 1 and np.all(w == w[0, 0])
        assert np.unique(raw[:, 0]).size > 1 or raw[0, 0] == 0      # what snap removes
        np.testing.assert_allclose(w, raw, rtol=2.0 ** -13, atol=0)


def test_snapped_gobo_renders_as_the_unsnapped_with_fewer_nodes(monkeypatch):
    """gobo_spot at 24^2: with ``snap`` the walk takes one texel's nodes whole (mean nodes
    visited per ray down by more than a third) and the in-scatter is the unsnapped one's to
    within snap's rounding (2^-13 of the weights)."""
    from conftest import SCENE_DIR
    from epi_scatter import Settings, render
    from epi_scatter.lights import textured
    setup = load_scene(str(SCENE_DIR / "gobo_spot.xml"), res=24)
    snapped = render(setup, Settings())
    monkeypatch.setattr(textured, "snap", lambda x: x)
    raw = render(load_scene(str(SCENE_DIR / "gobo_spot.xml"), res=24), Settings())
    a, b = snapped.inscatter, raw.inscatter
    assert b.max() > 0
    np.testing.assert_allclose(a, b, rtol=0, atol=2e-4 * b.max())
    assert snapped.stages["iterations"].mean() < 0.67 * raw.stages["iterations"].mean()


def test_projector_weight_and_cone(rng):
    """A projector: I(d) = pi scale E(uv) / cos^3 (irradiance pi scale E on the plane z = 1),
    to within snap's rounding (2^-13); a constant E makes a grey light whose lit cone is the
    frustum's half-diagonal; a coloured bitmap gives one pass per channel, each weighing by
    its channel."""
    import mitsuba as mi
    look = mi.ScalarTransform4f().look_at(origin=[0, 3, 0], target=[0, 0, 0], up=[0, 0, 1])
    light = _textured({"type": "projector", "fov": 40, "scale": 2.0, "to_world": look})
    assert light.kind == "projector" and light.grey
    half = math.atan(math.tan(math.radians(20)) * math.sqrt(2))
    assert half <= light.half_angle <= half + 2 * math.pi / 256
    d, local = _local_dirs(rng, light, spread=0.2)
    w = to_np(light.weight(to_vec3(d)))
    lit = np.all(np.abs(local[:, :2] / local[:, 2:]) < math.tan(math.radians(20)) * 0.99, 1)
    np.testing.assert_allclose(w[lit], (2 * math.pi / local[lit, 2] ** 3)[:, None] * np.ones(3),
                               rtol=1e-5 + 2.0 ** -13)          # float32 and snap's rounding
    assert np.all(w[np.any(np.abs(local[:, :2] / local[:, 2:]) > 0.37, 1)] == 0)
    bitmap = mi.Bitmap(rng.random((4, 8, 3)).astype(np.float32))
    colour = _textured({"type": "projector", "fov": 40, "to_world": look,
                        "irradiance": {"type": "bitmap", "bitmap": bitmap}})
    views = colour.passes()
    assert not colour.grey and [v.channel for v in views] == [0, 1, 2]
    full = to_np(colour.weight(to_vec3(d)))
    for c, v in enumerate(views):
        np.testing.assert_array_equal(v.intensity, np.eye(3)[c])
        np.testing.assert_allclose(to_np(v.weight(to_vec3(d))), full[:, c], rtol=1e-6)
    with pytest.raises(TypeError, match="no falloff"):
        colour.falloff(0.5)
