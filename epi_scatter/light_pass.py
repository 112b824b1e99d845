"""One light's in-scatter: the epipolar pass (frame -> slices -> rectified map -> min-max trees
-> low-rank tables -> epipolar samples -> radiance) over the camera rays that every light
shares. ``render`` runs one pass per light and sums them."""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from . import envelope
from .epipolar import (cone_gammas, gamma_at, hidden_rays, light_direction, make_frame,
                       screen_slices, sin_beta, view_angles)
from .epipolar_sampling import (needed_samples, ray_corners, sample_grid, sampled_inscatter,
                                trace_samples)
from .lowrank import PEAK_ROW_ERROR, Start, build_tables, phase_hg
from .minmax import build_tree, corrupt_slices
from .radiance import _accumulator, combine, inscatter_at_light, integrate, mass, own_light_ray
from .rectify import COARSE, rectify, shapes_gamma
from .shadow_map import render_shadow_map
from .scene import opaque
from .volume import ShiningIn

U_TRIM = 0.01     # table u range: an end moves to the visible range when that drops >= 1 %
SAMPLE_SHARE = 0.5   # epipolar samples are used when they are at most this share of the rays
AT_LIGHT = 0.01   # camera-light distance, in near clips, below which the camera is "at the light"
MIN_SHARE = 8     # the rectified map's needed range holds at least 1 / MIN_SHARE of its samples
START_DEPTH = 0.5   # sigma_t x (least start) above which the tables' rows start at the rays' start


@dataclass
class LightPass:
    """What one light's pass leaves: ``inscatter`` per camera ray (Dr.Jit colours, before the
    near-clip factor ``exp(sigma_t (start - offset))``: ``offset`` the distance from the camera
    at which the pass already counts the view attenuation, per ray, ``offset_of(direction,
    start)`` that of further rays; 0 / None: from the camera), ``inscatter_of(direction,
    start, depth)`` for further camera rays (None when the light adds nothing), and its
    per-ray tensors, stage tensors and objects, skips and warnings (the keys of ``Result``)."""
    inscatter: mi.Color3f
    inscatter_of: object = None
    offset: object = 0.0
    offset_of: object = None
    per_ray: dict = field(default_factory=dict)
    stages: dict = field(default_factory=dict)
    parts: dict = field(default_factory=dict)
    skipped: dict = field(default_factory=dict)
    warnings: dict = field(default_factory=dict)


def _gamma_samples(settings, gamma_need: float, gamma_full: float, skips: bool,
                   gamma_open: float = math.inf):
    """(samples, range) of the rectified map. It must reach ``need = min(gamma_need,
    gamma_open)``: beyond ``gamma_open`` every light ray misses every shape
    (``rectify.shapes_gamma``; the walk takes the rays' parts beyond the map as lit). Spacing
    ``min(gamma_full, MIN_SHARE need) / gamma_samples``: the default, or finer where the
    needed range would hold fewer than 1 / MIN_SHARE of the samples (a far light: the whole
    scene within a few default cells), over the smallest power-of-two number of samples that
    reaches ``need`` (all ``gamma_samples`` when not skipping)."""
    n = settings.gamma_samples
    need = min(gamma_need, gamma_open)
    dg = (min(gamma_full, MIN_SHARE * need) if need > 0 else gamma_full) / n
    if skips and need < n * dg:
        n = min(n, max(2, 1 << max(0, math.ceil(math.log2(max(need / dg, 1.0))))))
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


def frustum_vertices(camera, depth_max: float) -> np.ndarray:
    """Apex and far corners (5 x 3, world) of the camera's pyramid cut at camera-space
    ``z = depth_max``: it holds every visible point (distance <= depth_max implies z <=
    depth_max)."""
    x0, x1, y0, y1 = camera.window
    local = np.array([[x, y, 1.0] for x in (x0, x1) for y in (y0, y1)])
    far = camera.origin + depth_max * local @ camera.to_world[:3, :3].T
    return np.vstack([camera.origin, far])


def unlit_reason(light, camera, depth_max: float) -> str | None:
    """Why ``light`` cannot reach any visible point (zero intensity, a spot cone that misses
    the view frustum up to the farthest visible depth), or None."""
    if not np.any(light.intensity > 0):
        return "zero intensity"
    if not light.reaches(frustum_vertices(camera, depth_max)):
        return ("its cone misses the view frustum up to the farthest visible depth "
                f"({depth_max:.4g})")
    return None


def _ranges(settings, frame, slices, beta, gamma_min, gamma_max, gamma_open, skipped):
    """(n_gamma, gamma_range, u_range) of the screen's coverage: gamma and u only as far as
    the farthest visible point (gamma up to ``gamma_open`` only: ``_gamma_samples``)."""
    skips = settings.skips
    gamma_full = math.pi - slices.beta_range[0]
    span = dr.maximum(dr.pi - beta, 1e-7)
    ends = (dr.max(gamma_max), dr.min(gamma_min / span), dr.max(gamma_max / span))
    gamma_need, u_lo, u_hi = (float(v[0]) for v in ends)   # one wait
    n_gamma, gamma_range = _gamma_samples(settings, gamma_need, gamma_full, skips, gamma_open)
    u_range = (0.0, 1.0)
    if skips:   # u = gamma / (pi - beta) of the visible segments, 1e-4 margin
        lo = u_lo * (1 - 1e-4) - 1e-6
        hi = u_hi * (1 + 1e-4) + 1e-6
        u_range = (lo if lo >= U_TRIM else 0.0, hi if hi <= 1 - U_TRIM else 1.0)
    if gamma_open < gamma_need:
        skipped["gamma samples"] = (
            f"{n_gamma} of {settings.gamma_samples}, {gamma_range / n_gamma:.3g} rad apart, up "
            f"to gamma {gamma_range:.4g} rad: beyond {gamma_open:.4g} every light ray misses "
            "every shape (the rays' parts beyond are lit)")
    elif n_gamma < settings.gamma_samples:
        skipped["gamma samples"] = (f"{n_gamma} of {settings.gamma_samples}, "
                                    f"{gamma_range / n_gamma:.3g} rad apart: the farthest "
                                    f"visible point is at gamma {gamma_need:.4f} rad")
    if u_range != (0.0, 1.0):
        skipped["table range"] = ("u = gamma / (pi - beta) only over the visible "
                                  f"[{u_range[0]:.4g}, {u_range[1]:.4g}]")
    return n_gamma, gamma_range, u_range


def _visibility(setup, light, settings, cache, clock, frame, slices, alpha, gamma_max,
                n_gamma, gamma_range, gamma_open, out: LightPass):
    """(rect, tree, occluders): the rectified map and its min-max trees (None, None where
    nothing occludes a point light), with the checks of ``Settings.validate``; beyond
    ``gamma_open`` every light ray misses every shape."""
    skips, skipped = settings.skips, out.skipped
    occluders = not (skips and len(setup.scene.shapes()) == 0)
    if not occluders:
        skipped["shadow_map"] = skipped["rectify"] = "the scene has no shape: nothing occludes"
        source = None
    elif settings.rectification == "resample":
        build = lambda: render_shadow_map(setup.scene, light, settings.shadow_map_size)  # noqa: E731
        if cache is None:
            smap = build()
        else:
            smap, hit = cache.get("shadow_map", (id(setup.scene), light.key(),
                                                 settings.shadow_map_size), build,
                                  keep=setup.scene, slot=light.id)
            if hit:
                skipped["shadow_map"] = "reused from the frame cache (same light and geometry)"
        clock.lap("shadow_map", smap.distance)
        out.stages["shadow_map"] = lambda: np.asarray(smap.distance).reshape(-1, smap.res,
                                                                            smap.res)
        out.parts["shadow_map"] = source = smap
    else:
        source = setup.scene
        skipped["shadow_map"] = "rectification='trace' traces the rectified light rays"
    if not occluders and not light.weighted and settings.traversal == "tree":
        skipped["minmax"] = "no occluder and a point light: every ray is lit"
        return None, None, occluders
    limit = _slice_gamma_limit(slices, alpha, gamma_max) if skips and source is setup.scene \
        else None
    step = settings.rectify_step if skips else 1
    rect = rectify(frame, slices, n_gamma, gamma_range, light, source, limit, step,
                   gamma_open)
    clock.lap("rectify", rect.B)
    if limit is not None:     # read once the stage is done: the message needs no wait
        untraced = 1.0 - float(np.mean(np.minimum(np.asarray(limit) / gamma_range, 1)))
        if untraced > 0:
            skipped["rectified rays"] = (f"{untraced:.1%} not traced: beyond every "
                                         "visible point of their slice")
    if rect.chords:
        skipped["light rays"] = (
            f"{rect.traced} of {rect.n_slices * rect.n_gamma} traced: one in "
            f"{min(COARSE, rect.n_gamma)}, and every one of the intervals between those "
            "that meet the bounding box of another shape than the one rectangle or disk "
            "both their ends hit (the others miss, or are one chord of that plane)")
    tree = build_tree(rect, leaves_only=settings.traversal == "scan")
    clock.lap("minmax", tree.nodes)
    check_stage_data(settings, rect, tree, slices, alpha, clock, out)
    return rect, tree, occluders


def check_stage_data(settings, rect, tree, slices, alpha, clock, out: LightPass) -> None:
    """``Settings.validate``: the rays ``alpha`` that read a slice whose rectified map (or,
    with "trees", tree) holds invalid values (``minmax.corrupt_slices``) in
    ``out.per_ray["corrupt"]``, and named in ``out.warnings`` when there are any."""
    if settings.validate == "off":
        return
    check = settings.validate == "trees" and settings.traversal == "tree"
    bad = corrupt_slices(rect, tree if check else None)
    n_bad = int(dr.count(bad)[0])      # the rays are looked at only if one is bad
    corrupt = dr.zeros(mi.Bool, dr.width(alpha))
    if n_bad:
        i0, i1 = _ray_slices(slices, alpha)
        corrupt = dr.gather(mi.Bool, bad, i0) | dr.gather(mi.Bool, bad, i1)
    clock.lap("validate", corrupt)
    out.per_ray["corrupt"] = corrupt
    if n_bad and dr.any(corrupt)[0]:
        out.warnings["corrupt stage data"] = (
            f"{int(dr.count(corrupt)[0])} rays read one of {n_bad} "
            "slices whose rectified map or tree holds invalid values (NaN, out of "
            "[0, pi], or a node that is not the min/max below it): their in-scatter "
            "is unreliable (stages['corrupt'])")


def table_start(setup, frame, near: float, sigma_t, u_max: float) -> Start | None:
    """The tables' ``lowrank.Start`` (their rows from the rays' start, normalised there) when
    the least start, ``max(near, the camera's distance to the fog volume)``, is more than
    ``START_DEPTH`` optical depths into the medium, else None (the factor ``exp(sigma_t
    start)`` stays close to 1)."""
    cam, vol = setup.camera, setup.volume
    floor = 0.0 if vol is None or vol.camera_inside else vol.distance(cam.origin)
    if float(np.max(sigma_t)) * max(near, floor) <= START_DEPTH:
        return None
    f = cam.to_world[:3, :3] @ np.array([0.0, 0.0, 1.0])
    f /= np.linalg.norm(f)
    forward = 2.0 * math.atan2(np.linalg.norm(f - frame.a), np.linalg.norm(f + frame.a))
    return Start(near, forward, floor, frame.D, u_max)


def _tables(settings, cache, light, med, frame, slices, u_range, depth_max, skipped, warnings,
            start=None):
    """Low-rank tables of the light's kernel (``lowrank.build_tables``; rows from the rays'
    start with ``start``), attenuation-free where the whole visible path is optically thin,
    with a warning where the kernel grid does not resolve the phase peak
    (``lowrank.peak_grid``); returns (tables, sigma_t used)."""
    skips, tol = settings.skips, settings.table_tolerance if settings.skips else 0.0
    sigma_t = med.sigma_t
    depth = np.max(sigma_t) * (2 * depth_max + frame.D)  # >= sigma_t (t + r)
    if skips and med.g == 0 and 0 < depth <= tol:
        sigma_t = np.zeros(3)      # exp(-sigma_t (t + r)) >= 1 - tol on every visible path
        skipped["attenuation"] = (f"sigma_t (t + r) <= {depth:.2g} <= table_tolerance "
                                  f"{tol:g}: attenuation-free closed form")
    args = (tuple(sigma_t), frame.D, med.g, slices.beta_range, settings.kernel_grid,
            settings.rank, settings.table_samples, tol, u_range, start)
    build = lambda: build_tables(*args)   # noqa: E731
    tables, hit = (build(), False) if cache is None else cache.get("lowrank", args, build,
                                                                  slot=light.id)
    if hit:
        skipped["lowrank"] = "reused from the frame cache (same medium, D and ranges)"
    elif tables.exact:
        skipped["lowrank"] = tables.exact
    elif tables.ranks != (settings.rank,) * tables.channels:
        skipped["rank"] = f"ranks {tables.ranks} of {settings.rank} (table_tolerance {tol:g})"
    peak, error = tables.peak, max(tables.row_error, default=0.0)
    if not peak.resolved:
        warnings["phase peak"] = (
            f"1 - |g| = {peak.width:.3g}: the kernel grid's cell at the peak is "
            f"{peak.cell:.3g} rad of scattering angle, above {peak.limit:.3g} (kernel_grid "
            f"{settings.kernel_grid[0]}x{settings.kernel_grid[1]}): the tables do not resolve "
            "the phase function's peak, the in-scatter near it may be wrong")
    elif peak.normalise and error > PEAK_ROW_ERROR:
        warnings["phase peak"] = (
            f"1 - |g| = {peak.width:.3g}: the rank-{tables.rank} tables leave a relative error "
            f"of {error:.2g} on a row of the kernel grid, above {PEAK_ROW_ERROR:g}: the "
            "in-scatter may be wrong (a higher rank resolves the peak)")
    return tables, sigma_t


def halo_floor(camera, k: int) -> float:
    """Smallest beta of the halo factor. A ray exactly through the light has an infinite halo
    1/sin(beta). Pixel-centre rays are point samples: exact down to 1e-6 rad. Supersampled
    rays (k x k cells a pixel) estimate the cell average: within half a cell radius p of the
    light, 1/beta takes its cell average 2/p."""
    return 0.25 * camera.pixel_angle / k if k > 1 else 1e-6


def frame_slices(setup, frame, cam, settings, cache, light, epipole_key):
    """``screen_slices`` of ``frame`` on the sensor, from ``cache`` (None: built) where one is
    given: keyed by the camera's pose, window and pixels, ``epipole_key`` (what places the
    epipole: a light's position, the sun's axis) and the slice settings, one entry per light."""
    build = lambda: screen_slices(frame, cam, setup.scene.sensors()[0],  # noqa: E731
                                  settings.slices, settings.slice_spacing)
    key = (cam.to_world.tobytes(), cam.window, cam.width, cam.height, epipole_key,
           settings.slices, settings.slice_spacing)
    return build() if cache is None else cache.get("slices", key, build, slot=light.id)[0]


def visibility_check(frame, tables, scene, light, sigma_s_I, inscatter, beta, alpha,
                     gamma_min, gamma_max, beta_min, sigma_t, g: float, t0, offset,
                     floor: float, pixel_angle: float, mixed=None, hidden=None):
    """The pass's ``inscatter`` on its checked camera rays (``envelope.visibility_rays``)
    against the same tables over the rays' own traced light rays (``envelope.
    visibility_sums``, ``radiance.combine``), both with the image's near-clip factor, as
    ``VisibilityCheck`` (its floor: ``floor`` x the tables' unshadowed in-scatter; rays in the
    light's core, where the halo is clamped, count as exact; ``mixed``: per ray the mass of
    the leaves where the blended slices disagree, ``Inscatter.mixed_mass``, a stratum where
    they are blended, not resolved; None: none; ``hidden``: the rays in the arcs of shapes
    between slices, a stratum, ``epipolar.hidden_rays``). A light with a cone: each ray's
    segment cut to the light rays inside it (``cone_gammas``), so that a beam lighting a
    short stretch of a ray gets all the parts and not a few (a projector behind the camera's
    rays' nearest point to it lit 3e-4 of their unweighted in-scatter)."""
    idx, weight = envelope.visibility_rays(beta, pixel_angle, mixed, hidden)
    b, a, g0, g1, s0 = (dr.gather(mi.Float, v, idx) for v in
                        (beta, alpha, gamma_min, gamma_max, t0))
    off = dr.gather(mi.Float, offset, idx) if isinstance(offset, mi.Float) else mi.Float(offset)
    inner = (b > envelope.CORE) & (b < dr.pi - envelope.CORE)
    lo, hi = g0, dr.select(inner, g1, g0)
    if light.cone() is not None:          # the parts cut only where the light shines
        c0, c1 = cone_gammas(frame, a, *light.cone())
        lo = dr.maximum(lo, c0)
        hi = dr.maximum(dr.minimum(hi, c1), lo)
    dr.eval(b, a, g0, g1, s0, off, inner, lo, hi)   # one kernel (the check's gathers read them)

    def density(ray, gamma, on):              # the exact kernel per unit gamma, weighed
        return lit_density(frame, light, sigma_s_I, sigma_t, g, dr.gather(mi.Float, b, ray),
                           dr.gather(mi.Float, a, ray), dr.gather(mi.Float, s0, ray), gamma, on)
    sums, exact = envelope.visibility_sums(
        b, lo, hi,
        lambda ray, x, on: own_light_ray(frame, scene, light, dr.gather(mi.Float, b, ray),
                                         dr.gather(mi.Float, a, ray), x, on),
        lambda ray: _accumulator(tables, dr.gather(mi.Float, b, ray)),
        lambda ray, sums: mass(tables, dr.gather(mi.Float, b, ray), sums),
        tables.channels * tables.rank, light.weight_edges, density)
    acc = _accumulator(tables, b)
    free = acc(acc(tuple(dr.zeros(mi.Float, dr.width(b)) for _ in sums), g1, 1.0, True), g0,
               -1.0, True)                                     # unshadowed: the scale's floor
    span = mi.Float64(dr.select(g1 > g0, s0 - off, 0.0))   # no fog: 0, not inf x 0
    ours, ref, floor = (envelope.at_image(v, sigma_t, span) for v in (
        dr.gather(mi.Color3f, inscatter, idx), combine(frame, tables, sigma_s_I, b, sums,
                                                       beta_min),
        combine(frame, tables, sigma_s_I * floor, b, free, beta_min)))
    ref = [dr.select(inner, r, o) for r, o in zip(ref, ours)]
    exact = [dr.select(inner, x, o) for x, o in zip(exact, ours)]
    return envelope.read_visibility(idx, weight, ours, ref, floor, exact)


def lit_density(frame, light, sigma_s_I, sigma_t, g: float, beta, alpha, t0, gamma, active):
    """Per channel (Float64), the in-scatter per unit gamma of the view ray (beta, alpha) at
    ``gamma`` as the image has it, the light ray lit: ``sigma_s I w rho(beta + gamma) exp(
    -sigma_t (t - t0 + r)) / (D sin beta)`` (``dt / r^2 = dgamma / (D sin beta)``; ``t = D
    sin(gamma) / sin(beta + gamma)``, ``r = D sin(beta) / sin(beta + gamma)``; w the light's
    weight of the light ray), the exact kernel that the tables stand for."""
    F = mi.Float64
    b, gam = F(beta), F(gamma)
    sb, sbg = F(sin_beta(beta)), dr.sin(b + gam)
    D = opaque(frame.D, F)
    t, r = D * dr.sin(gam) / sbg, D * sb / sbg
    w = F(light.weight(light_direction(frame, alpha, mi.Float(gamma))))
    k = w * phase_hg(dr.cos(b + gam), g) / (D * sb)
    return [opaque(float(si), F) * k * dr.exp(-opaque(float(st), F) * (t - F(t0) + r))
            for si, st in zip(np.broadcast_to(sigma_s_I, 3), np.broadcast_to(sigma_t, 3))]


def light_pass(setup, light, rays, fog, settings, cache, clock, near: float, far: float,
               depth_max: float) -> LightPass:
    """The in-scatter of ``light`` over the camera rays ``rays`` (``depth.CameraRays``), on
    their segments ``fog = (t0, t1)`` in the medium (camera distances; ``volume.fog_segment``):
    skipped when the light reaches no point of them, along each view ray when the camera sits
    at the light, else the epipolar pass. The medium scatters (``render`` checks)."""
    cam, med = setup.camera, setup.medium
    N = dr.width(rays.depth)
    out = LightPass(dr.zeros(mi.Color3f, N))
    skipped = out.skipped
    frame = make_frame(cam.origin, light.position)
    skips = settings.skips
    unlit = unlit_reason(light, cam, depth_max) if skips else None
    if unlit is not None:
        skipped["light"] = f"reaches no visible point: {unlit}"
        return out
    if frame.D <= AT_LIGHT * near:    # attenuation counted from the rays' start
        out.inscatter_of = functools.partial(inscatter_at_light, light, med)
        out.inscatter = out.inscatter_of(rays.direction, *fog)
        out.offset, out.offset_of = fog[0], lambda direction, start: start
        clock.lap("radiance", out.inscatter)
        skipped["epipolar stages"] = (f"the camera is at the light (D = {frame.D:.3g} <= "
                                      f"{AT_LIGHT} x near clip): integrated along each view ray")
        return out
    slices = frame_slices(setup, frame, cam, settings, cache, light,
                          tuple(np.ravel(light.position).tolist()))
    beta, alpha = view_angles(frame, rays.direction)
    gamma_min = gamma_at(beta, fog[0], frame.D)
    gamma_max = gamma_at(beta, fog[1], frame.D)
    clock.lap("epipolar", beta, alpha, gamma_min, gamma_max)
    shapes = shapes_gamma(setup.scene, frame)
    gamma_open = math.inf if light.weighted else shapes
    n_gamma, gamma_range, u_range = _ranges(settings, frame, slices, beta, gamma_min,
                                            gamma_max, gamma_open, skipped)
    cells = shapes * n_gamma / gamma_range     # >= gamma_samples / MIN_SHARE if unweighted
    if cells < settings.gamma_samples / MIN_SHARE:
        out.warnings["coarse visibility"] = (
            f"the shapes span {cells:.3g} cells of the rectified map, seen from the light "
            f"(fewer than {settings.gamma_samples / MIN_SHARE:.4g}): a far light with a cone "
            "or a texture, whose map must also cover the rays beyond the shapes; shadows may "
            "be misplaced by up to a cell")
    rect, tree, occluders = _visibility(setup, light, settings, cache, clock, frame, slices,
                                        alpha, gamma_max, n_gamma, gamma_range, gamma_open,
                                        out)
    start = table_start(setup, frame, near, med.sigma_t, u_range[1])
    tables, sigma_t = _tables(settings, cache, light, med, frame, slices, u_range, depth_max,
                              skipped, out.warnings, start)
    clock.lap("lowrank")
    beta_min = halo_floor(cam, settings.subpixels)
    sigma_s_I = med.sigma_s * light.intensity

    def integrate_rays(b, a, g0, g1, interpolate=settings.slice_interpolation == "linear",
                       beta_min=beta_min, mixed_mass=settings.validate != "off"):
        return integrate(frame, slices, rect, tree, tables, sigma_s_I, b, a, g0, g1,
                         interpolate,
                         setup.scene if settings.resolve_edges and (occluders or light.weighted)
                         else None, light,
                         beta_min=beta_min, skip_uniform=skips and settings.traversal == "tree",
                         traversal=settings.traversal, mixed_mass=mixed_mass)

    def inscatter_of(direction, start, depth):      # the rays of refined cells: finer, and
        b, a = view_angles(frame, direction)        # not checked (no mixed_mass)
        return integrate_rays(b, a, gamma_at(b, start, frame.D), gamma_at(b, depth, frame.D),
                              mixed_mass=False, beta_min=halo_floor(cam, settings.subpixels
                                                  * settings.inscatter_refine)).radiance
    ins = None
    if light.weight_edges:       # a texture's edges cross the slices: no interpolation
        skipped["epipolar sampling"] = ("not used: the light's weight has edges (a texture, "
                                        "a fog volume's silhouette) that samples would blur")
    elif skips and settings.sample_spacing > 0 and tree is not None:
        grid = sample_grid(slices, cam, settings.sample_spacing)
        corners = ray_corners(grid, slices, beta, alpha)
        needed = needed_samples(grid, slices, corners)
        if dr.width(needed) <= SAMPLE_SHARE * dr.width(beta):
            samples = trace_samples(setup.scene, frame, cam, near, far, grid, slices, needed,
                                    setup.volume)
            clock.lap("sampling", samples.gamma_max)
            ins = sampled_inscatter(frame, tables, sigma_s_I, sigma_t, med.g, samples, corners,
                                    integrate_rays, beta, alpha, gamma_min, gamma_max,
                                    settings.sample_tolerance, beta_min)
            out.per_ray["sampled"] = ins.sampled
    if ins is None:
        ins = integrate_rays(beta, alpha, gamma_min, gamma_max)
    out.inscatter, out.inscatter_of = ins.radiance, inscatter_of
    if start is not None:
        out.offset = start.distance(beta)
        out.offset_of = lambda direction, t0: start.distance(view_angles(frame, direction)[0])
    clock.lap("radiance", ins.radiance, ins.intervals, ins.iterations)
    out.parts["table check"] = envelope.table_check(
        frame, tables, sigma_s_I, rays.direction, beta, gamma_min, gamma_max, beta_min,
        med.sigma_t, med.g, *fog, out.offset, None if rect is None or rect.weight is None
        else envelope.Weights(rect, slices, alpha, settings.slice_interpolation == "linear",
                              0.0 if isinstance(light, ShiningIn) else settings.table_tolerance))
    if (occluders or light.weight_edges) and settings.validate != "off":
        out.parts["visibility check"] = visibility_check(
            frame, tables, setup.scene, light, sigma_s_I, ins.radiance, beta, alpha, gamma_min,
            gamma_max, beta_min, med.sigma_t, med.g, fog[0], out.offset,
            settings.table_tolerance if light.weighted else 1.0, cam.pixel_angle,
            ins.mixed_mass, hidden_rays(frame, slices, setup.scene, alpha) if occluders else None)
    clock.lap("envelope")
    if ins.sampled is not None:
        skipped["per-ray integration"] = (
            f"{int(dr.count(ins.sampled)[0])} of {dr.width(beta)} rays interpolated from "
            f"{ins.samples} epipolar samples ({settings.sample_spacing:g} pixels apart)")
    if ins.closed_form:
        skipped["tree walk"] = (f"{ins.closed_form} of {dr.width(beta)} rays: their slices are "
                                "uniformly lit or shadowed (closed form)")
    out.per_ray.update(beta=beta, alpha=alpha, gamma_min=gamma_min, gamma_max=gamma_max,
                       slice=slices.coordinate(alpha), intervals=ins.intervals,
                       iterations=ins.iterations, unfinished=ins.unfinished,
                       mixed_leaves=ins.mixed)
    out.stages.update(alphas=slices.alphas, lowrank_A=tables.A, lowrank_G=tables.G,
                      singular_values=tables.singular_values)
    if rect is not None:
        S = slices.count
        nodes = lambda: np.asarray(tree.nodes).reshape(S, 2 * n_gamma, 2)   # noqa: E731
        out.stages.update(rectified=lambda: np.asarray(rect.B).reshape(S, n_gamma),
                          minmax_min=lambda: nodes()[:, :, 0],
                          minmax_max=lambda: nodes()[:, :, 1])
        if rect.weight is not None:
            out.stages["spot_weight"] = lambda: np.asarray(rect.weight).reshape(S, n_gamma)
    out.parts.update(frame=frame, slices=slices, rectified=rect, minmax=tree, lowrank=tables,
                     inscatter=ins)
    return out
