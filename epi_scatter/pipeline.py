"""The pipeline: compose the stages. One camera pass (depth and the surface term of every
light), then one epipolar pass per light (``light_pass``: frame, slices, rectified map, min-max
trees, low-rank tables, epipolar samples, radiance), then the sum. Each stage lives in its own
module."""
from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace

import drjit as dr
import mitsuba as mi
import numpy as np

from . import envelope
from .depth import nonplanar_pixels, per_ray, pixels, ray_extent, refine_cells, trace_camera
from .light_pass import LightPass, light_pass
from .sun_pass import sun_pass
from .lowrank import BLAS
from .radiance import WALKERS
from .scene import UNSUPPORTED_EMITTERS, SceneSetup, load_scene, vec3
from .volume import fog_segment, seen_from_inside

RECTIFICATION_MODES = ("trace", "resample")
SLICE_INTERPOLATION = ("linear", "nearest")
VALIDATE = ("map", "trees", "off")   # rectified map only (cheap), also the trees, nothing


@dataclass(frozen=True)
class Settings:
    """Algorithm settings. Defaults give the accuracy the project promises (README)."""
    slices: int | None = None          # epipolar slices over the screen's alpha range (None: auto)
    slice_spacing: float = 2.0         # auto slices: largest distance between slices, pixels
    gamma_samples: int = 1024          # rectified samples per slice (power of two: tree leaves)
    rectification: str = "trace"       # "trace" the light rays, or "resample" a shadow map
    rectify_step: int = 4              # trace, > 1: point lights take exact chords over free
                                       # intervals where rectify.chords_pay, the sun traces every
                                       # k-th ray and chords of a planar primitive between (1: all)
    shadow_map_size: int = 1024        # texels per face edge (resample mode only)
    kernel_grid: tuple[int, int] = (64, 64)   # (K_beta, K_u) samples for the SVD
    rank: int = 4                      # kept singular values
    table_samples: int = 1024          # samples of the 1D tables A_m(beta), G_m(u)
    slice_interpolation: str = "linear"  # "linear" between the two nearest slices, or "nearest"
    resolve_edges: bool = True         # linear: trace a ray's own light rays where slices disagree
    subpixels: int = 1                 # n x n camera rays per pixel (1: pixel centres)
    surface_refine: int = 4            # subpixels > 1: m x m surface samples per cell at edges
    inscatter_refine: int = 4          # subpixels > 1: m x m in-scatter rays per cell at edges
    traversal: str = "tree"            # "tree": min-max trees; "scan": every leaf (ablation)
    sample_spacing: float = 11.0       # pixels between epipolar samples along a slice (0: off)
    sample_tolerance: float = 0.15     # interpolate where misplaced gamma <= this x lit length
    table_tolerance: float = 1e-3      # adaptive rank and attenuation-free tables (relative error)
    validate: str = "map"              # report rays on invalid data: "map", "trees" (also);
                                       # and check visibility on sampled rays; "off": neither
    skips: bool = True                 # skip what the scene does not need (False: run everything,
                                       # every ray integrated itself: no epipolar sampling)
    unsupported_emitters: str = "error"  # "error", or "ignore": render the supported lights and
                                         # name the others in Result.warnings

    def __post_init__(self):
        def need(ok, name, what):
            if not ok:
                raise ValueError(f"Settings.{name}={getattr(self, name)!r}: {what}")
        need(self.slices is None or (isinstance(self.slices, int) and self.slices >= 1), "slices",
             "must be None (auto) or an integer >= 1")
        need(self.slice_spacing > 0, "slice_spacing", "must be > 0 pixels")
        g = self.gamma_samples
        need(isinstance(g, int) and g >= 2 and g & (g - 1) == 0, "gamma_samples",
             "must be a power of two >= 2")
        need(self.rectification in RECTIFICATION_MODES, "rectification",
             f"supported: {', '.join(RECTIFICATION_MODES)}")
        k = self.rectify_step
        need(isinstance(k, int) and k >= 1 and k & (k - 1) == 0, "rectify_step",
             "must be a power of two >= 1 (1: every light ray traced)")
        need(isinstance(self.shadow_map_size, int) and self.shadow_map_size >= 1,
             "shadow_map_size", "must be an integer >= 1")
        kb, ku = self.kernel_grid
        need(kb >= 2 and ku >= 2, "kernel_grid", "needs at least 2 x 2 samples")
        need(1 <= self.rank <= min(kb, ku), "rank", f"must be in 1..{min(kb, ku)} (kernel grid)")
        need(self.table_samples >= 2, "table_samples", "must be >= 2")
        need(self.slice_interpolation in SLICE_INTERPOLATION, "slice_interpolation",
             f"supported: {', '.join(SLICE_INTERPOLATION)}")
        need(isinstance(self.subpixels, int) and self.subpixels >= 1, "subpixels",
             "must be an integer >= 1")
        for name in ("surface_refine", "inscatter_refine"):
            need(isinstance(getattr(self, name), int) and getattr(self, name) >= 1, name,
                 "must be an integer >= 1")
        need(self.traversal in WALKERS, "traversal", f"supported: {', '.join(WALKERS)}")
        need(self.sample_spacing >= 0, "sample_spacing", "must be >= 0 pixels (0: off)")
        need(self.sample_tolerance >= 0, "sample_tolerance", "must be >= 0")
        need(0 <= self.table_tolerance < 1, "table_tolerance", "must be in [0, 1)")
        need(self.validate in VALIDATE, "validate", f"supported: {', '.join(VALIDATE)}")
        need(self.unsupported_emitters in UNSUPPORTED_EMITTERS, "unsupported_emitters",
             f"supported: {', '.join(UNSUPPORTED_EMITTERS)}")

    @classmethod
    def preset(cls, name: str, base: Settings | None = None) -> Settings:
        """``base`` (default ``Settings()``) with the fields of ``PRESETS[name]`` replaced."""
        if name not in PRESETS:
            raise ValueError(f"preset {name!r}: supported: {', '.join(PRESETS)}")
        return replace(base or cls(), **PRESETS[name])


#: in-scatter relMSE against the oracle (256x256) that each preset reaches on every bench scene
#: (shafts_point, facing_light, spot_window, colonnade; other scenes are not checked by it)
PRESET_LEVELS = {"draft": 1e-3, "standard": 1e-4, "reference": 1e-5}
#: the cheapest settings of the presets sweep that reach PRESET_LEVELS (the fields that differ
#: from the defaults), as ``python -m validation.bench presets`` selects them (reports/presets.md)
PRESETS = {"draft": {"gamma_samples": 256},
           "standard": {"slice_spacing": 8.0, "gamma_samples": 512},
           "reference": {"gamma_samples": 2048, "sample_spacing": 4.0}}


class Stages(Mapping):
    """``Result.stages``: numpy tensors by name, each made from its Dr.Jit array when first
    read (a caller that wants the image alone does not copy the trees)."""

    def __init__(self, items: dict):
        self._items = items      # name -> numpy array, or a function that makes it

    def __getitem__(self, name):
        value = self._items[name]
        if callable(value):
            value = self._items[name] = value()
        return value

    def __iter__(self):
        return iter(self._items)

    def __len__(self):
        return len(self._items)


@dataclass
class LightResult:
    """One light's part of a render (``Result.lights[emitter id]``).

    ``inscatter``: numpy HxWx3 float32, this light's share of ``Result.inscatter`` (the parts
    sum to it). ``stages``, ``parts``, ``timings``, ``skipped``, ``warnings``: as in ``Result``,
    for this light's pass alone (rectified map, trees, tables, the per-ray beta, alpha,
    gamma, slice, intervals, ...). ``skipped["light"]`` says why a light reaching no visible
    point was not rendered.
    """
    kind: str
    inscatter: np.ndarray
    stages: Mapping = field(default_factory=dict)
    parts: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    skipped: dict = field(default_factory=dict)
    warnings: dict = field(default_factory=dict)


@dataclass
class Result:
    """What ``render`` returns.

    ``image``, ``inscatter``, ``surface``: numpy HxWx3 float32 linear radiance, every light
    summed. ``lights``: each light's ``LightResult``, by emitter id, in the scene's order.
    ``stages``: numpy tensors of every stage (``Stages``: each converted when first read).
    Per camera ray (HxW, or HxWxN for N subpixel rays; x3 for colours): depth, surface, and
    per light beta, alpha, gamma_min, gamma_max, slice, intervals (lit runs), iterations (tree
    nodes visited), unfinished, corrupt (read a slice with invalid data,
    ``minmax.corrupt_slices``; unless ``Settings.validate="off"``). Per slice: rectified
    (S x n, radians), minmax_min / minmax_max (S x 2n heap), alphas (S), spot_weight (S x n),
    and shadow_map (F x res x res) in resample mode. Tables: lowrank_A (C x r x n_beta),
    lowrank_G (C x r x n_u), singular_values (C x K).
    ``parts``: the stages' own result objects (Slices, Rectified, MinMaxTree, LowRankTables,
    ...), to call single stages again. ``timings``: seconds per stage (Dr.Jit synchronised);
    ``image``: the rest of the frame, outside the stages' clocks (the fog segments, the
    near-clip factor, the image's checks and warnings, the numpy images); ``total``: the whole
    ``render`` call, what a caller waits.
    ``skipped``: stages not run, with the reason. ``warnings``: what may be wrong and where.
    ``stages``, ``parts``, ``timings``, ``skipped`` and ``warnings`` hold the camera pass's
    entries and every light's: under their own names when the scene has one light, as
    ``"<light id>/<name>"`` when it has several (``lights[id]`` has them unprefixed).
    """
    image: np.ndarray
    inscatter: np.ndarray
    surface: np.ndarray
    stages: Mapping = field(default_factory=dict)
    parts: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    skipped: dict = field(default_factory=dict)
    warnings: dict = field(default_factory=dict)
    lights: dict = field(default_factory=dict)

    def _repr_png_(self) -> bytes:
        """``image`` as a PNG, how Jupyter shows a Result: ``tonemap.png_bytes`` at exposure
        0, the pixels that ``epi-scatter render -o out.png`` writes."""
        from .tonemap import png_bytes
        return png_bytes(self.image)


class FrameCache:
    """Stage results reused across frames (pass the same object to ``render``).

    The light's shadow map (resample mode) does not depend on the camera: it is keyed by the
    Mitsuba scene object, the light and the map size, so it stays valid while that scene's
    geometry is not edited (call ``clear`` after editing it; moving the sensor is fine).
    The low-rank tables and the slices are keyed by everything they are built from (tables:
    medium, D, beta and u ranges, table settings; slices: the camera's pose, window and
    pixels, the light's position, the slice settings). One entry per stage and light;
    ``hits`` counts the reuses per stage. ``stages``: the stages kept (None: all; the others
    are built on every call). ``announce``: whether ``get`` says that a value was reused (the
    passes then name it in ``Result.skipped``); False: it says built, as for a cache of values
    that only their inputs determine, whose reuse changes nothing the Result holds.
    """

    def __init__(self, stages=None, announce: bool = True):
        self._entries, self.hits, self.stages, self.announce = {}, {}, stages, announce

    def get(self, stage: str, key, build, keep=None, slot=None):
        """(value, reused) of ``stage`` for ``key``, built by ``build()`` when absent; one
        entry per stage and ``slot`` (a light's id). ``keep`` is held with the entry (an object
        whose ``id`` is part of ``key`` must outlive it)."""
        if self.stages is not None and stage not in self.stages:
            return build(), False
        if (stage, slot, key) in self._entries:
            self.hits[stage] = self.hits.get(stage, 0) + 1
            return self._entries[stage, slot, key][0], self.announce
        value = build()
        self._entries = {k: v for k, v in self._entries.items() if k[:2] != (stage, slot)}
        self._entries[stage, slot, key] = (value, keep)
        return value, False

    def clear(self):
        self._entries.clear()


#: a render without a FrameCache reuses the stages keyed by all they are built from (a still
#: scene rendered again rebuilds neither, and its Result is the same; the shadow map, keyed
#: by the scene object, is not kept: its geometry may have been edited in between)
KEYED_BY_INPUTS = FrameCache(stages=("lowrank", "slices"), announce=False)


class _Clock:
    """Per-stage wall time; Dr.Jit work is evaluated and synchronised before each reading."""

    def __init__(self):
        self.timings, self._t = {}, time.perf_counter()
        self.start = self._t

    def lap(self, name, *values):
        """Time since the last lap, added to ``name``'s (a stage run once per pass)."""
        dr.eval(*values)
        dr.sync_thread()
        now = time.perf_counter()
        self.timings[name] = self.timings.get(name, 0.0) + now - self._t
        self._t = now


def _near_clip(inscatter, start, medium):
    """Mitsuba's camera rays start at the near clip, and enter a fog volume where they meet
    it: the medium in front neither scatters (gamma_min) nor attenuates, as in volpath, so
    the in-scatter, attenuated from ``offset`` on (``LightPass.offset``: 0, the camera, or
    where its tables' rows start, ``lowrank.Start``), is multiplied by ``exp(sigma_t
    start)``, ``start`` = (the start of ``volume.fog_segment``) - offset. In log space: that
    factor overflows float32 beyond 88 optical depths, and 0 * inf would be NaN where the
    in-scatter underflowed."""
    out = dr.exp(dr.log(inscatter) + vec3(medium.sigma_t, mi.Color3f) * start)
    return dr.select((inscatter > 0) & dr.isfinite(out), out, 0.0)   # overflow: ``_overflow``


FLOAT32_EXP = 88.0   # exp beyond this overflows float32


def _overflow(inscatter, clipped, start, medium, entry: float, warnings) -> None:
    """Name in ``warnings`` the rays whose factor ``exp(sigma_t start)`` overflowed float32 in
    ``_near_clip`` (``clipped``: its result), their in-scatter set to 0: the medium in front
    of where the rays start (the near clip, a fog volume's entry) is so thick that the tables'
    kernel, which counts it, underflows. The factor is >= 1, so a positive ``inscatter``
    clipped to 0 overflowed. Looked at only when ``sigma_t start`` can exceed
    ``FLOAT32_EXP``: bounded first, with no reduction, by ``entry``, the farthest entry into
    the fog of the rays that meet it (``start`` = that entry - an offset >= 0; a ray that
    misses the fog has no in-scatter)."""
    sigma = float(np.max(medium.sigma_t))
    if sigma * entry <= FLOAT32_EXP - 8:
        return
    depth = sigma * float(dr.max(start)[0])
    if depth <= FLOAT32_EXP - 8:
        return
    bad = (inscatter > 0) & (clipped == 0)
    lost = int(dr.count(bad[0] | bad[1] | bad[2])[0])
    if lost:
        warnings["near-clip overflow"] = (
            f"{lost} rays start {depth:.3g} optical depths into the medium (sigma_t x start > "
            f"{FLOAT32_EXP:g}): exp(sigma_t start) overflows float32 and their in-scatter is "
            "set to 0; the tables cannot represent so thick a medium in front of the near "
            "clip or the fog volume's entry")


def _fog(setup: SceneSetup, direction, start, depth):
    """The camera rays' segments in the medium (``volume.fog_segment``)."""
    return fog_segment(setup.volume, setup.camera.origin, direction, start, depth)


def _entry(fog) -> float:
    """The farthest entry ``t0`` into the fog of the rays whose segment ``(t0, t1)`` is not
    empty; -1 where none is."""
    return float(dr.max(dr.select(fog[1] > fog[0], fog[0], -1.0))[0])


def _fine_inscatter(setup: SceneSetup, ray, p: LightPass, medium):
    """In-scatter of the camera rays ``ray`` (``refine_cells``' fine grid, where a shaft or
    depth edge runs through a pixel, as the antialiased oracle refines it), from the pass
    ``p``'s ``inscatter_of`` and ``offset_of``."""
    pi = setup.scene.ray_intersect_preliminary(ray, coherent=True)
    fog = _fog(setup, ray.d, *ray_extent(setup, ray, pi.is_valid(), pi.t))
    offset = 0.0 if p.offset_of is None else p.offset_of(ray.d, fog[0])
    return _near_clip(p.inscatter_of(ray.d, *fog), fog[0] - offset, medium)


def _merged(own: dict, lights: dict) -> dict:
    """``own`` and each light's entries (``lights``: id -> dict): under their own names for
    one light, as ``"<id>/<name>"`` for several."""
    out = dict(own)
    for lid, entries in lights.items():
        out.update(entries if len(lights) == 1 else
                   {f"{lid}/{k}": v for k, v in entries.items()})
    return out


def _channel_passes(passes: list) -> LightPass:
    """One light's passes, one per colour channel (a coloured texture), as one: in-scatter
    summed, every other entry under ``"<r|g|b>/<name>"``; a skip or warning that every pass
    has alike (the light reaches no visible point, ...) also under its own name."""
    if len(passes) == 1:
        return passes[0]
    out = LightPass(sum((p.inscatter for p in passes[1:]), passes[0].inscatter),
                    offset=passes[0].offset, offset_of=passes[0].offset_of)  # one geometry
    if all(p.inscatter_of is not None for p in passes):
        def inscatter_of(*rays):
            return sum((p.inscatter_of(*rays) for p in passes[1:]), passes[0].inscatter_of(*rays))
        out.inscatter_of = inscatter_of
    for c, p in zip("rgb", passes):
        for name in ("per_ray", "stages", "parts", "skipped", "warnings"):
            getattr(out, name).update({f"{c}/{k}": v for k, v in getattr(p, name).items()})
    for name in ("skipped", "warnings"):
        first, *rest = (getattr(p, name) for p in passes)
        getattr(out, name).update({k: v for k, v in first.items()
                                   if all(other.get(k) == v for other in rest)})
    return out


def _light_result(setup, settings, light, rays, fog, med, near, far, depth_max, entry, cache):
    """(LightResult, per-ray in-scatter) of one light: its ``light_pass`` (one per colour
    channel for a coloured texture, ``Light.passes``; as the fog volume receives it,
    ``volume.seen_from_inside``), the near-clip factor, and the refinement of supersampled
    cells where its in-scatter is not planar."""
    cam, n = setup.camera, settings.subpixels
    clock = _Clock()
    p = _channel_passes([sun_pass(setup, view, rays, fog, settings, cache, clock)
                         if view.kind == "directional" else
                         light_pass(setup, view, rays, fog, settings, cache, clock, near, far,
                                    depth_max)
                         for view in seen_from_inside(setup.volume, light).passes()])
    ins = _near_clip(p.inscatter, fog[0] - p.offset, med)
    _overflow(p.inscatter, ins, fog[0] - p.offset, med, entry, p.warnings)
    if n > 1 and settings.inscatter_refine > 1 and p.inscatter_of is not None:
        ins, p.parts["inscatter_refined"] = refine_cells(
            setup, ins, n, settings.inscatter_refine, nonplanar_pixels,
            lambda ray: _fine_inscatter(setup, ray, p, med))
        clock.lap("refine", ins)
    stages = Stages({**p.stages, **{k: (lambda v=v: per_ray(v, cam, n))
                                    for k, v in p.per_ray.items()}})
    return LightResult(light.kind, pixels(ins, cam, n), stages, p.parts, clock.timings,
                       p.skipped, p.warnings), ins


@BLAS.wrap(limits=1, user_api="blas")   # BLAS's threads spin after small products, on our cores
def render(scene, settings: Settings | None = None, cache: FrameCache | None = None,
           sensor=0) -> Result:
    """Render ``scene`` (path, scene dict, ``mitsuba.Scene`` or SceneSetup) with the algorithm:
    the camera pass, one ``light_pass`` per light, their sum.

    ``settings``: None takes those of the scene's epipolar integrator, else the defaults.
    ``cache``: a FrameCache shared by the frames of a sequence (shadow map, tables and slices
    reuse); None: ``KEYED_BY_INPUTS`` (tables and slices).
    ``sensor``: index or ``mitsuba.Sensor`` of the camera (not for a SceneSetup, which has
    its own)."""
    from .integrator import difference, settings_in   # the plugin module imports this one
    setup = scene if isinstance(scene, SceneSetup) else load_scene(
        scene, settings and settings.unsupported_emitters, sensor)
    settings = settings or settings_in(setup.scene) or Settings()
    cam, med, n = setup.camera, setup.medium, settings.subpixels
    clock = _Clock()
    rays = trace_camera(setup, n, settings.surface_refine)
    clock.lap("depth", rays.depth, rays.surface)
    sensor = setup.scene.sensors()[0]
    near, far = float(sensor.near_clip()), float(sensor.far_clip())
    skipped, warnings, lights, figures = {}, {}, {}, {}
    if setup.ignored:
        warnings["ignored emitters"] = (
            f"{', '.join(setup.ignored)} not rendered (unsupported kind; Settings."
            "unsupported_emitters='ignore'): the image lacks their light")
    if (differs := difference(setup.scene.integrator())) is not None:
        warnings["integrator"] = differs
    inscatter = dr.zeros(mi.Color3f, dr.width(rays.depth))
    fog = _fog(setup, rays.direction, rays.start, rays.depth)
    if med is None or not np.any(med.sigma_s > 0):
        skipped["inscatter"] = ("the scene has no medium" if med is None
                                else "the medium does not scatter (sigma_s = 0)")
    elif (entry := _entry(fog)) < 0 and setup.volume is not None:
        skipped["inscatter"] = "no view ray meets the fog volume"
    else:
        depth_max = float(dr.max(fog[1])[0])
        checked, seen = [], []  # each light's tables against their quadrature, its map
                                # against its own light rays (envelope)
        for light in setup.lights:
            lights[light.id], ins = _light_result(setup, settings, light, rays, fog, med, near,
                                                  far, depth_max, entry,
                                                  (cache or KEYED_BY_INPUTS)
                                                  if settings.skips else None)
            inscatter = ins if len(setup.lights) == 1 else inscatter + ins
            checked.append((lights[light.id].parts, ins))
            seen += envelope.pass_checks(lights[light.id].parts, "visibility check")
        warnings.update(envelope.table_error(envelope.light_checks(checked)))
        figures["visibility figure"], figures["lit figure"] = envelope.visibility_figures(
            seen, inscatter)
        warnings.update(envelope.visibility_error(seen, figures["visibility figure"]))
        warnings.update(envelope.lit_error(seen, figures["lit figure"], warnings))
    surface = pixels(rays.surface, cam, n)
    ins_img = next(iter(lights.values())).inscatter if len(lights) == 1 else \
        pixels(inscatter, cam, n)
    image = surface + ins_img
    own = {k: (lambda v=v: per_ray(v, cam, n)) for k, v in
           (("depth", rays.depth), ("surface", rays.surface))}
    stages = _merged(own, {lid: {k: (lambda s=lr.stages, k=k: s[k]) for k in lr.stages}
                           for lid, lr in lights.items()})
    timings = _merged(clock.timings, {lid: lr.timings for lid, lr in lights.items()})
    dr.sync_thread()
    total = time.perf_counter() - clock.start
    timings["image"] = total - sum(timings.values())   # outside the stages' clocks
    timings["total"] = total
    return Result(image, ins_img, surface, Stages(stages),
                  _merged({"rays": rays, **figures},
                          {lid: lr.parts for lid, lr in lights.items()}),
                  timings, asdict(settings),
                  _merged(skipped, {lid: lr.skipped for lid, lr in lights.items()}),
                  _merged(warnings, {lid: lr.warnings for lid, lr in lights.items()}), lights)
