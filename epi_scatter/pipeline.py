"""The pipeline: compose the stages (scene -> depth/surface -> shadow map -> rectified map ->
min-max trees -> low-rank tables -> radiance). Each stage lives in its own module."""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from .depth import trace_camera
from .epipolar import gamma_at, make_frame, screen_slices, view_angles
from .lowrank import build_tables
from .minmax import build_tree
from .radiance import WALKERS, inscatter_at_light, integrate
from .rectify import rectify
from .scene import SceneSetup, load_scene, vec3
from .shadow_map import render_shadow_map

RECTIFICATION_MODES = ("trace", "resample")
AT_LIGHT = 0.01   # camera-light distance, in near clips, below which the camera is "at the light"
SLICE_INTERPOLATION = ("linear", "nearest")


@dataclass(frozen=True)
class Settings:
    """Algorithm settings. Defaults give the accuracy the project promises (README)."""
    slices: int | None = None          # epipolar slices over the screen's alpha range (None: auto)
    slice_spacing: float = 1.0         # auto slices: largest distance between slices, pixels
    gamma_samples: int = 1024          # rectified samples per slice (power of two: tree leaves)
    rectification: str = "trace"       # "trace" the light rays, or "resample" a shadow map
    shadow_map_size: int = 1024        # texels per face edge (resample mode only)
    kernel_grid: tuple[int, int] = (64, 64)   # (K_beta, K_u) samples for the SVD
    rank: int = 4                      # kept singular values
    table_samples: int = 1024          # samples of the 1D tables A_m(beta), G_m(u)
    slice_interpolation: str = "linear"  # "linear" between the two nearest slices, or "nearest"
    resolve_edges: bool = True         # linear: trace a ray's own light rays where slices disagree
    subpixels: int = 1                 # n x n camera rays per pixel (1: pixel centres)
    traversal: str = "tree"            # "tree": min-max trees; "scan": every leaf (ablation)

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
        need(self.traversal in WALKERS, "traversal", f"supported: {', '.join(WALKERS)}")


@dataclass
class Result:
    """What ``render`` returns.

    ``image``, ``inscatter``, ``surface``: numpy HxWx3 float32 linear radiance.
    ``stages``: numpy tensors of every stage. Per camera ray (HxW, or HxWxN for N subpixel
    rays; x3 for colours): depth, surface, beta, alpha, gamma_min, gamma_max, slice,
    intervals (lit runs), iterations (tree nodes visited), unfinished. Per slice:
    rectified (S x n, radians), minmax_min / minmax_max (S x 2n heap), alphas (S), and
    shadow_map (F x res x res) in resample mode. Tables: lowrank_A (C x r x n_beta),
    lowrank_G (C x r x n_u), singular_values (C x K).
    ``parts``: the stages' own result objects (Slices, Rectified, MinMaxTree, LowRankTables,
    ...), to call single stages again. ``timings``: seconds per stage (Dr.Jit synchronised).
    ``skipped``: stages not run, with the reason.
    """
    image: np.ndarray
    inscatter: np.ndarray
    surface: np.ndarray
    stages: dict = field(default_factory=dict)
    parts: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    skipped: dict = field(default_factory=dict)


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
    """Average n x n subpixel rays into an HxW(x3) numpy image."""
    a = np.asarray(values, dtype=np.float64)
    a = a.T if a.ndim == 2 else a
    return a.reshape(cam.height, cam.width, n * n, *a.shape[1:]).mean(axis=2).astype(np.float32)


def render(scene, settings: Settings | None = None) -> Result:
    """Render ``scene`` (path, scene dict, ``mitsuba.Scene`` or SceneSetup) with the algorithm."""
    settings = settings or Settings()
    setup = scene if isinstance(scene, SceneSetup) else load_scene(scene)
    cam, light, med = setup.camera, setup.light, setup.medium
    clock = _Clock()
    rays = trace_camera(setup, settings.subpixels)
    clock.lap("depth", rays.depth, rays.surface)
    n = settings.subpixels
    per_ray = {"depth": rays.depth, "surface": rays.surface}
    stages, parts, skipped = {}, {"rays": rays}, {}
    inscatter = dr.zeros(mi.Color3f, dr.width(rays.depth))
    frame = make_frame(cam.origin, light.position)
    near = float(mi.traverse(setup.scene.sensors()[0])["near_clip"])
    if med is None or not np.any(med.sigma_s > 0):
        skipped["inscatter"] = ("the scene has no medium" if med is None
                                else "the medium does not scatter (sigma_s = 0)")
    elif frame.D <= AT_LIGHT * near:
        inscatter = inscatter_at_light(light, med, rays.direction, rays.start, rays.depth)
        clock.lap("radiance", inscatter)
        skipped["epipolar stages"] = (f"the camera is at the light (D = {frame.D:.3g} <= "
                                      f"{AT_LIGHT} x near clip): integrated along each view ray")
    else:
        slices = screen_slices(frame, cam, setup.scene.sensors()[0], settings.slices,
                               settings.slice_spacing)
        beta, alpha = view_angles(frame, rays.direction)
        gamma_min = gamma_at(beta, rays.start, frame.D)
        gamma_max = gamma_at(beta, rays.depth, frame.D)
        gamma_range = math.pi - slices.beta_range[0]
        clock.lap("epipolar", beta, alpha, gamma_min, gamma_max)
        if settings.rectification == "resample":
            smap = render_shadow_map(setup.scene, light, settings.shadow_map_size)
            clock.lap("shadow_map", smap.distance)
            stages["shadow_map"] = np.asarray(smap.distance).reshape(-1, smap.res, smap.res)
            parts["shadow_map"] = source = smap
        else:
            source = setup.scene
            skipped["shadow_map"] = "rectification='trace' traces the rectified light rays"
        rect = rectify(frame, slices, settings.gamma_samples, gamma_range, light, source)
        clock.lap("rectify", rect.B)
        tree = build_tree(rect, leaves_only=settings.traversal == "scan")
        clock.lap("minmax", tree.nodes)
        tables = build_tables(med.sigma_t, frame.D, med.g, slices.beta_range,
                              settings.kernel_grid, settings.rank, settings.table_samples)
        clock.lap("lowrank")
        # A ray exactly through the light has an infinite halo 1/sin(beta). Pixel-centre rays
        # are point samples: exact down to 1e-6 rad. Supersampled rays estimate the pixel
        # average: within half a cell radius p of the light, 1/beta takes its cell average 2/p.
        ins = integrate(frame, slices, rect, tree, tables, med.sigma_s * light.intensity,
                        beta, alpha, gamma_min, gamma_max, settings.slice_interpolation == "linear",
                        setup.scene if settings.resolve_edges else None, light,
                        beta_min=(0.25 * math.radians(cam.fov_x) / cam.width / settings.subpixels
                                  if settings.subpixels > 1 else 1e-6),
                        traversal=settings.traversal)
        inscatter = ins.radiance
        clock.lap("radiance", inscatter, ins.intervals, ins.iterations)
        per_ray.update(beta=beta, alpha=alpha, gamma_min=gamma_min, gamma_max=gamma_max,
                       slice=slices.coordinate(alpha), intervals=ins.intervals,
                       iterations=ins.iterations, unfinished=ins.unfinished,
                       mixed_leaves=ins.mixed)
        S, g = slices.count, settings.gamma_samples
        stages.update(rectified=np.asarray(rect.B).reshape(S, g),
                      minmax_min=np.asarray(tree.nodes)[0::2].reshape(S, 2 * g),
                      minmax_max=np.asarray(tree.nodes)[1::2].reshape(S, 2 * g),
                      alphas=slices.alphas, lowrank_A=tables.A, lowrank_G=tables.G,
                      singular_values=tables.singular_values)
        if rect.weight is not None:
            stages["spot_weight"] = np.asarray(rect.weight).reshape(S, g)
        parts.update(frame=frame, slices=slices, rectified=rect, minmax=tree, lowrank=tables,
                     inscatter=ins)
    if med is not None:
        # Mitsuba's camera rays start at the near clip (``rays.start`` from the camera): the
        # medium in front of it neither scatters (gamma_min) nor attenuates, as in volpath.
        inscatter = inscatter * dr.exp(vec3(med.sigma_t, mi.Color3f) * rays.start)
    stages.update({k: _per_ray(v, cam, n) for k, v in per_ray.items()})
    surface = _pixels(rays.surface, cam, n)
    ins_img = _pixels(inscatter, cam, n)
    clock.timings["total"] = sum(clock.timings.values())
    return Result(surface + ins_img, ins_img, surface, stages, parts, clock.timings,
                  asdict(settings), skipped)
