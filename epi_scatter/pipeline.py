"""The pipeline: compose the stages (scene -> depth/surface -> shadow map -> rectified map ->
min-max trees -> low-rank tables -> epipolar samples -> radiance). Each stage lives in its own
module."""
from __future__ import annotations

import functools
import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from .depth import nonplanar_pixels, ray_extent, refine_cells, trace_camera
from .epipolar import gamma_at, make_frame, screen_slices, view_angles
from .epipolar_sampling import (needed_samples, ray_corners, sample_grid, sampled_inscatter,
                                trace_samples)
from .lowrank import BLAS, build_tables
from .minmax import build_tree, corrupt_slices
from .radiance import WALKERS, inscatter_at_light, integrate
from .rectify import COARSE, rectify
from .scene import SceneSetup, load_scene, vec3
from .shadow_map import render_shadow_map

RECTIFICATION_MODES = ("trace", "resample")
U_TRIM = 0.01     # table u range: an end moves to the visible range when that drops >= 1 %
SAMPLE_SHARE = 0.5   # epipolar samples are used when they are at most this share of the rays
AT_LIGHT = 0.01   # camera-light distance, in near clips, below which the camera is "at the light"
SLICE_INTERPOLATION = ("linear", "nearest")
VALIDATE = ("map", "trees", "off")   # rectified map only (cheap), also the trees, nothing


@dataclass(frozen=True)
class Settings:
    """Algorithm settings. Defaults give the accuracy the project promises (README)."""
    slices: int | None = None          # epipolar slices over the screen's alpha range (None: auto)
    slice_spacing: float = 2.0         # auto slices: largest distance between slices, pixels
    gamma_samples: int = 1024          # rectified samples per slice (power of two: tree leaves)
    rectification: str = "trace"       # "trace" the light rays, or "resample" a shadow map
    rectify_step: int = 4              # trace: every k-th light ray traced, the others from chords
                                       # of one planar primitive where they may (1: all traced)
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
    validate: str = "map"              # report rays on invalid data: "map", "trees" (also), "off"
    skips: bool = True                 # skip what the scene does not need (False: run everything,
                                       # every ray integrated itself: no epipolar sampling)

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
class Result:
    """What ``render`` returns.

    ``image``, ``inscatter``, ``surface``: numpy HxWx3 float32 linear radiance.
    ``stages``: numpy tensors of every stage (``Stages``: each converted when first read).
    Per camera ray (HxW, or HxWxN for N subpixel rays; x3 for colours): depth, surface, beta,
    alpha, gamma_min, gamma_max, slice, intervals (lit runs), iterations (tree nodes visited),
    unfinished, corrupt (read a slice with invalid data, ``minmax.corrupt_slices``; unless
    ``Settings.validate="off"``). Per slice: rectified (S x n, radians), minmax_min /
    minmax_max (S x 2n heap), alphas (S), and shadow_map (F x res x res) in resample mode.
    Tables: lowrank_A (C x r x n_beta), lowrank_G (C x r x n_u), singular_values (C x K).
    ``parts``: the stages' own result objects (Slices, Rectified, MinMaxTree, LowRankTables,
    ...), to call single stages again. ``timings``: seconds per stage (Dr.Jit synchronised).
    ``skipped``: stages not run, with the reason. ``warnings``: what went wrong and where.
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


class FrameCache:
    """Stage results reused across frames (pass the same object to ``render``).

    The light's shadow map (resample mode) does not depend on the camera: it is keyed by the
    Mitsuba scene object, the light and the map size, so it stays valid while that scene's
    geometry is not edited (call ``clear`` after editing it; moving the sensor is fine).
    The low-rank tables are keyed by everything they are built from (medium, D, beta and u
    ranges, table settings). ``hits`` counts the reuses per stage.
    """

    def __init__(self):
        self._entries, self.hits = {}, {}

    def get(self, stage: str, key, build, keep=None):
        """(value, reused) of ``stage`` for ``key``, built by ``build()`` when absent. ``keep``
        is held with the entry (an object whose ``id`` is part of ``key`` must outlive it)."""
        if (stage, key) in self._entries:
            self.hits[stage] = self.hits.get(stage, 0) + 1
            return self._entries[stage, key][0], True
        value = build()
        self._entries = {k: v for k, v in self._entries.items() if k[0] != stage}  # one per stage
        self._entries[stage, key] = (value, keep)
        return value, False

    def clear(self):
        self._entries.clear()


class _Clock:
    """Per-stage wall time; Dr.Jit work is evaluated and synchronised before each reading."""

    def __init__(self):
        self.timings, self._t = {}, time.perf_counter()

    def lap(self, name, *values):
        dr.eval(*values)
        dr.sync_thread()
        now = time.perf_counter()
        self.timings[name] = now - self._t
        self._t = now


def _per_ray(values, cam, n) -> np.ndarray:
    """Per-ray Dr.Jit values as numpy HxW(xN)(x3), N = n*n subpixel rays."""
    a = np.asarray(values)
    a = a.T if a.ndim == 2 else a
    a = a.reshape(cam.height, cam.width, n * n, *a.shape[1:])
    return a[:, :, 0] if n == 1 else a


def _pixels(values, cam, n) -> np.ndarray:
    """Average n x n subpixel rays into an HxW(x3) numpy image (float32)."""
    if n == 1:                          # one ray per pixel: its value
        return _per_ray(values, cam, 1).astype(np.float32)
    a = np.asarray(values, dtype=np.float64)
    a = a.T if a.ndim == 2 else a
    return a.reshape(cam.height, cam.width, n * n, *a.shape[1:]).mean(axis=2).astype(np.float32)


def _near_clip(inscatter, start, medium):
    """Mitsuba's camera rays start at the near clip (``start`` from the camera): the medium in
    front of it neither scatters (gamma_min) nor attenuates, as in volpath, so the in-scatter
    is multiplied by ``exp(sigma_t start)``. In log space: that factor overflows float32
    beyond 88 optical depths, and 0 * inf would be NaN where the in-scatter underflowed."""
    return dr.select(inscatter > 0, dr.exp(dr.log(inscatter) + vec3(
        medium.sigma_t, mi.Color3f) * start), 0.0)


def _fine_inscatter(setup: SceneSetup, ray, inscatter_of, medium):
    """In-scatter of the camera rays ``ray`` (``refine_cells``' fine grid, where a shaft or
    depth edge runs through a pixel, as the antialiased oracle refines it);
    ``inscatter_of(direction, start, depth)``: the in-scatter of camera rays."""
    pi = setup.scene.ray_intersect_preliminary(ray, coherent=True)
    start, depth = ray_extent(setup, ray, pi.is_valid(), pi.t)
    return _near_clip(inscatter_of(ray.d, start, depth), start, medium)


def _light_key(light) -> tuple:
    return (light.kind, *np.round(np.asarray(light.position, float), 9), *(
        () if light.kind == "point" else (*np.round(light.axis, 9), light.cutoff, light.beam_width)))


def _gamma_samples(settings: Settings, gamma_need: float, gamma_full: float, skips: bool):
    """(samples, range): the default spacing ``gamma_full / gamma_samples``, over the smallest
    power-of-two number of samples that reaches ``gamma_need`` (everything when not skipping)."""
    n, dg = settings.gamma_samples, gamma_full / settings.gamma_samples
    if skips and gamma_need < gamma_full:
        n = min(n, max(2, 1 << max(0, math.ceil(math.log2(max(gamma_need / dg, 1.0))))))
    return n, n * dg


def _ray_slices(slices, alpha):
    """The two slices around each ray (the nearest one is either)."""
    c = mi.Int32(dr.floor(slices.coordinate(alpha)))
    return slices.index(c), slices.index(c + 1)


def _slice_gamma_limit(slices, alpha, gamma_max):
    """Per slice, the largest gamma_max of the rays that read the slice, either of the two
    around a ray. One scatter: the maximum over the rays whose first slice it is, or the slice
    before (a ray's second slice is the next one, or its first at the clamped ends)."""
    first = dr.zeros(mi.Float, slices.count)
    dr.scatter_reduce(dr.ReduceOp.Max, first, gamma_max, _ray_slices(slices, alpha)[0],
                      mode=dr.ReduceMode.Direct)   # atomics per lane: faster than Local here
    i = dr.arange(mi.Int32, slices.count)
    limit = dr.maximum(first, dr.gather(mi.Float, first, slices.index(i - 1)))
    dr.eval(limit)
    return limit


@BLAS.wrap(limits=1, user_api="blas")   # BLAS's threads spin after small products, on our cores
def render(scene, settings: Settings | None = None, cache: FrameCache | None = None) -> Result:
    """Render ``scene`` (path, scene dict, ``mitsuba.Scene`` or SceneSetup) with the algorithm.

    ``cache``: a FrameCache shared by the frames of a sequence (shadow map and tables reuse)."""
    settings = settings or Settings()
    setup = scene if isinstance(scene, SceneSetup) else load_scene(scene)
    cam, light, med = setup.camera, setup.light, setup.medium
    clock = _Clock()
    rays = trace_camera(setup, settings.subpixels, settings.surface_refine)
    clock.lap("depth", rays.depth, rays.surface)
    n = settings.subpixels
    per_ray = {"depth": rays.depth, "surface": rays.surface}
    stages, parts, skipped, warnings = {}, {"rays": rays}, {}, {}
    inscatter, inscatter_of = dr.zeros(mi.Color3f, dr.width(rays.depth)), None
    frame = make_frame(cam.origin, light.position)
    sensor = mi.traverse(setup.scene.sensors()[0])
    near, far = float(sensor["near_clip"]), float(sensor["far_clip"])
    skips, tol = settings.skips, settings.table_tolerance if settings.skips else 0.0
    cache = cache if skips else None
    if med is None or not np.any(med.sigma_s > 0):
        skipped["inscatter"] = ("the scene has no medium" if med is None
                                else "the medium does not scatter (sigma_s = 0)")
    elif frame.D <= AT_LIGHT * near:
        inscatter_of = functools.partial(inscatter_at_light, light, med)
        inscatter = inscatter_of(rays.direction, rays.start, rays.depth)
        clock.lap("radiance", inscatter)
        skipped["epipolar stages"] = (f"the camera is at the light (D = {frame.D:.3g} <= "
                                      f"{AT_LIGHT} x near clip): integrated along each view ray")
    else:
        slices = screen_slices(frame, cam, setup.scene.sensors()[0], settings.slices,
                               settings.slice_spacing)
        beta, alpha = view_angles(frame, rays.direction)
        gamma_min = gamma_at(beta, rays.start, frame.D)
        gamma_max = gamma_at(beta, rays.depth, frame.D)
        clock.lap("epipolar", beta, alpha, gamma_min, gamma_max)
        gamma_full = math.pi - slices.beta_range[0]
        # Screen coverage: gamma and u only as far as the farthest visible point.
        span = dr.maximum(dr.pi - beta, 1e-7)
        ends = (dr.max(gamma_max), dr.min(gamma_min / span), dr.max(gamma_max / span),
                dr.max(rays.depth))
        gamma_need, u_lo, u_hi, depth_max = (float(v[0]) for v in ends)   # one wait
        n_gamma, gamma_range = _gamma_samples(settings, gamma_need, gamma_full, skips)
        u_range = (0.0, 1.0)
        if skips:   # u = gamma / (pi - beta) of the visible segments, 1e-4 margin
            lo = u_lo * (1 - 1e-4) - 1e-6
            hi = u_hi * (1 + 1e-4) + 1e-6
            u_range = (lo if lo >= U_TRIM else 0.0, hi if hi <= 1 - U_TRIM else 1.0)
        if n_gamma < settings.gamma_samples:
            skipped["gamma samples"] = (f"{n_gamma} of {settings.gamma_samples}: the farthest "
                                        f"visible point is at gamma {gamma_need:.4f} rad")
        if u_range != (0.0, 1.0):
            skipped["table range"] = ("u = gamma / (pi - beta) only over the visible "
                                      f"[{u_range[0]:.4g}, {u_range[1]:.4g}]")
        occluders = not (skips and len(setup.scene.shapes()) == 0)
        point_free = not occluders and light.kind == "point" and settings.traversal == "tree"
        if not occluders:
            skipped["shadow_map"] = skipped["rectify"] = "the scene has no shape: nothing occludes"
            source = None
        elif settings.rectification == "resample":
            build = lambda: render_shadow_map(setup.scene, light, settings.shadow_map_size)  # noqa: E731
            if cache is None:
                smap = build()
            else:
                smap, hit = cache.get("shadow_map", (id(setup.scene), _light_key(light),
                                                     settings.shadow_map_size), build,
                                      keep=setup.scene)
                if hit:
                    skipped["shadow_map"] = "reused from the frame cache (same light and geometry)"
            clock.lap("shadow_map", smap.distance)
            stages["shadow_map"] = lambda: np.asarray(smap.distance).reshape(-1, smap.res,
                                                                            smap.res)
            parts["shadow_map"] = source = smap
        else:
            source = setup.scene
            skipped["shadow_map"] = "rectification='trace' traces the rectified light rays"
        rect = tree = limit = None
        if skips and source is setup.scene:
            limit = _slice_gamma_limit(slices, alpha, gamma_max)
        if point_free:
            skipped["minmax"] = "no occluder and a point light: every ray is lit"
        else:
            step = settings.rectify_step if skips else 1
            rect = rectify(frame, slices, n_gamma, gamma_range, light, source, limit, step)
            clock.lap("rectify", rect.B)
            if limit is not None:     # read once the stage is done: the message needs no wait
                untraced = 1.0 - float(np.mean(np.minimum(np.asarray(limit) / gamma_range, 1)))
                if untraced > 0:
                    skipped["rectified rays"] = (f"{untraced:.1%} not traced: beyond every "
                                                 "visible point of their slice")
            if step > 1 and source is setup.scene:
                skipped["light rays"] = (
                    f"{rect.traced} of {rect.n_slices * rect.n_gamma} traced: one in "
                    f"{max(step, min(COARSE, rect.n_gamma))}, one in {step} where bounding boxes "
                    "of other shapes are near, and those between that may not take the chord of "
                    "one planar primitive")
            tree = build_tree(rect, leaves_only=settings.traversal == "scan")
            clock.lap("minmax", tree.nodes)
            if settings.validate != "off":    # the trees are built here: checked on request
                check = settings.validate == "trees" and settings.traversal == "tree"
                bad = corrupt_slices(rect, tree if check else None)
                n_bad = int(dr.count(bad)[0])      # the rays are looked at only if one is bad
                corrupt = dr.zeros(mi.Bool, dr.width(alpha))
                if n_bad:
                    i0, i1 = _ray_slices(slices, alpha)
                    corrupt = dr.gather(mi.Bool, bad, i0) | dr.gather(mi.Bool, bad, i1)
                clock.lap("validate", corrupt)
                per_ray["corrupt"] = corrupt
                if n_bad and dr.any(corrupt)[0]:
                    warnings["corrupt stage data"] = (
                        f"{int(dr.count(corrupt)[0])} rays read one of {n_bad} "
                        "slices whose rectified map or tree holds invalid values (NaN, out of "
                        "[0, pi], or a node that is not the min/max below it): their in-scatter "
                        "is unreliable (stages['corrupt'])")
        sigma_t = med.sigma_t
        depth = np.max(sigma_t) * (2 * depth_max + frame.D)  # >= sigma_t (t + r)
        if skips and med.g == 0 and 0 < depth <= tol:
            sigma_t = np.zeros(3)      # exp(-sigma_t (t + r)) >= 1 - tol on every visible path
            skipped["attenuation"] = (f"sigma_t (t + r) <= {depth:.2g} <= table_tolerance "
                                      f"{tol:g}: attenuation-free closed form")
        args = (tuple(sigma_t), frame.D, med.g, slices.beta_range, settings.kernel_grid,
                settings.rank, settings.table_samples, tol, u_range)
        build = lambda: build_tables(*args)   # noqa: E731
        tables, hit = (build(), False) if cache is None else cache.get("lowrank", args, build)
        if hit:
            skipped["lowrank"] = "reused from the frame cache (same medium, D and ranges)"
        elif tables.exact:
            skipped["lowrank"] = tables.exact
        elif tables.ranks != (settings.rank,) * tables.channels:
            skipped["rank"] = f"ranks {tables.ranks} of {settings.rank} (table_tolerance {tol:g})"
        clock.lap("lowrank")
        # A ray exactly through the light has an infinite halo 1/sin(beta). Pixel-centre rays
        # are point samples: exact down to 1e-6 rad. Supersampled rays (k x k cells a pixel)
        # estimate the cell average: within half a cell radius p of the light, 1/beta takes its
        # cell average 2/p.
        def halo_floor(k):
            return 0.25 * math.radians(cam.fov_x) / cam.width / k if k > 1 else 1e-6
        beta_min = halo_floor(settings.subpixels)

        def integrate_rays(b, a, g0, g1, interpolate=settings.slice_interpolation == "linear",
                           beta_min=beta_min):
            return integrate(frame, slices, rect, tree, tables, med.sigma_s * light.intensity,
                             b, a, g0, g1, interpolate,
                             setup.scene if settings.resolve_edges and occluders else None, light,
                             beta_min=beta_min, skip_uniform=skips and settings.traversal == "tree",
                             traversal=settings.traversal)

        def inscatter_of(direction, start, depth):      # the rays of refined cells: finer
            b, a = view_angles(frame, direction)
            return integrate_rays(b, a, gamma_at(b, start, frame.D), gamma_at(b, depth, frame.D),
                                  beta_min=halo_floor(settings.subpixels
                                                      * settings.inscatter_refine)).radiance
        ins = None
        if skips and settings.sample_spacing > 0 and tree is not None:
            grid = sample_grid(slices, cam, settings.sample_spacing)
            corners = ray_corners(grid, slices, beta, alpha)
            needed = needed_samples(grid, slices, corners)
            if dr.width(needed) <= SAMPLE_SHARE * dr.width(beta):
                samples = trace_samples(setup.scene, frame, cam, near, far, grid, slices, needed)
                clock.lap("sampling", samples.gamma_max)
                ins = sampled_inscatter(frame, tables, med.sigma_s * light.intensity, sigma_t,
                                        med.g, samples, corners, integrate_rays,
                                        beta, alpha, gamma_min, gamma_max,
                                        settings.sample_tolerance, beta_min)
                per_ray["sampled"] = ins.sampled
        if ins is None:
            ins = integrate_rays(beta, alpha, gamma_min, gamma_max)
        inscatter = ins.radiance
        clock.lap("radiance", inscatter, ins.intervals, ins.iterations)
        if ins.sampled is not None:
            skipped["per-ray integration"] = (
                f"{int(dr.count(ins.sampled)[0])} of {dr.width(beta)} rays interpolated from "
                f"{ins.samples} epipolar samples ({settings.sample_spacing:g} pixels apart)")
        if ins.closed_form:
            skipped["tree walk"] = (f"{ins.closed_form} of {dr.width(beta)} rays: their slices are "
                                    "uniformly lit or shadowed (closed form)")
        per_ray.update(beta=beta, alpha=alpha, gamma_min=gamma_min, gamma_max=gamma_max,
                       slice=slices.coordinate(alpha), intervals=ins.intervals,
                       iterations=ins.iterations, unfinished=ins.unfinished,
                       mixed_leaves=ins.mixed)
        stages.update(alphas=slices.alphas, lowrank_A=tables.A, lowrank_G=tables.G,
                      singular_values=tables.singular_values)
        if rect is not None:
            S = slices.count
            nodes = lambda: np.asarray(tree.nodes).reshape(S, 2 * n_gamma, 2)   # noqa: E731
            stages.update(rectified=lambda: np.asarray(rect.B).reshape(S, n_gamma),
                          minmax_min=lambda: nodes()[:, :, 0], minmax_max=lambda: nodes()[:, :, 1])
            if rect.weight is not None:
                stages["spot_weight"] = lambda: np.asarray(rect.weight).reshape(S, n_gamma)
        parts.update(frame=frame, slices=slices, rectified=rect, minmax=tree, lowrank=tables,
                     inscatter=ins)
    if med is not None:
        inscatter = _near_clip(inscatter, rays.start, med)
    if n > 1 and settings.inscatter_refine > 1 and inscatter_of is not None:
        inscatter, parts["inscatter_refined"] = refine_cells(
            setup, inscatter, n, settings.inscatter_refine, nonplanar_pixels,
            lambda ray: _fine_inscatter(setup, ray, inscatter_of, med))
        clock.lap("refine", inscatter)
    stages.update({k: (lambda v=v: _per_ray(v, cam, n)) for k, v in per_ray.items()})
    surface = _pixels(rays.surface, cam, n)
    ins_img = _pixels(inscatter, cam, n)
    clock.timings["total"] = sum(clock.timings.values())
    return Result(surface + ins_img, ins_img, surface, Stages(stages), parts, clock.timings,
                  asdict(settings), skipped, warnings)
