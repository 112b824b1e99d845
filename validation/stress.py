"""Stress cases (issue 6): random placements, media and settings, each rendered and checked.

A case is a point of the unit cube ``[0, 1]^N_UNIT`` plus a light placement (``PLACEMENTS``);
``case_from_unit`` maps it to a scene and settings, so that the random long mode (numpy) and
the property-based tests (hypothesis, which likes the cube's corners: sigma_t = 0, g = +-0.99,
1 slice, 2 gamma samples, 1x1 images) draw from the same space. ``check_case`` renders it and
checks: the image is finite and >= 0, every tree walk ended within its bound (``2 n`` nodes,
n the gamma samples used), and the in-scatter relMSE against the oracle (physical light
paths, ``shadow_epsilon = 0``), floored at the unshadowed scale (``floored_relmse``), is
within ``error_bound(case)``. ``run`` checks many cases and
``write_summary`` records them (JSON + Markdown) under ``reports/``.
"""
from __future__ import annotations

import json
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass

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
    tau = 0.0 if u[3] < 0.05 else SIGMA_T_D_MAX * (u[3] - 0.05) / 0.95
    gamma = 1 << (1 + round(12 * u[7]))
    slices = max(1, round(4096 ** u[6]))
    while slices > 1 and slices * gamma > max_samples:
        slices //= 2
    return Case(placement, tuple(float(x) for x in light), tau / D, u[4], G_MAX * (2 * u[5] - 1),
                slices, gamma, 1 + min(15, int(16 * u[8])), 1 + min(15, int(16 * u[9])),
                1 + min(15, int(16 * u[10])), u[11] >= 0.5,
                "resample" if u[12] >= 0.75 else "trace")


def random_case(rng: np.random.Generator) -> Case:
    """A uniformly drawn case."""
    return case_from_unit(PLACEMENTS[rng.integers(len(PLACEMENTS))], rng.random(N_UNIT))


def scene_of(case: Case) -> dict:
    """The case's Mitsuba scene dict: camera in the medium, the point light, a floor at y = -1
    and (``occluder``) a sphere between them."""
    import mitsuba as mi
    diffuse = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.6, 0.6, 0.6]}}
    T = mi.ScalarTransform4f()
    d = {"type": "scene",
         "camera": {"type": "perspective", "fov": FOV,
                    "to_world": T.look_at(origin=list(CAMERA), target=[0, 0, 0], up=[0, 1, 0]),
                    "film": {"type": "hdrfilm", "width": case.width, "height": case.height,
                             "rfilter": {"type": "box"}},
                    "medium": {"type": "homogeneous", "sigma_t": case.sigma_t,
                               "albedo": case.albedo, "phase": {"type": "hg", "g": case.g}}},
         "light": {"type": "point", "position": list(case.light),
                   "intensity": {"type": "rgb", "value": [10.0] * 3}},
         "floor": {"type": "rectangle", "bsdf": diffuse,
                   "to_world": T.translate([0, -1, 0]).rotate([1, 0, 0], -90).scale(5.0)}}
    if case.occluder:
        d["ball"] = {"type": "sphere", "center": [0.3, 0.2, 0.5], "radius": 0.4, "bsdf": diffuse}
    return d


def settings_of(case: Case):
    from epi_scatter.pipeline import Settings
    return Settings(slices=case.slices, gamma_samples=case.gamma_samples, rank=case.rank,
                    rectification=case.rectification, shadow_map_size=64)


NEAR_CLIP = 0.01                # Mitsuba's default near clip (the scenes here keep it)


def known_failure(case: Case) -> str | None:
    """Why the case may be outside what the method handles (a label: the case is checked as
    any other, its failures counted apart), or None.

    sigma_t near > 1 (camera rays start at the near clip, ``start >= near``): the render
    multiplies the in-scatter by exp(sigma_t start) (volpath's rays start there), which
    amplifies the tables' error, relative to the kernel's peak over the whole segment
    camera-light, by that factor. Found by this suite with the light inside the near-clip
    sphere (relMSE 0.06 .. 1e94) and just outside it (D = 0.013 .. 0.042: relMSE 0.06 .. 1e3).
    """
    if case.sigma_t * NEAR_CLIP > 1.0:
        return "sigma_t near > 1: table error x exp(sigma_t start)"
    return None


SHAPES_SIZE = 10.0              # the floor's side: the shapes' extent
COARSE_CELLS = 8                # fewer gamma cells than this over a visible segment: coarse
COARSE = "coarse visibility: only 0 <= ours <= 1.1 x unshadowed is guaranteed"


def error_bound(case: Case) -> tuple[float, str]:
    """In-scatter (floored) relMSE bound against the oracle and its reason.

    Coarse visibility (< 64 gamma samples, < 16 slices, the 64^2 shadow map, or the shapes,
    SHAPES_SIZE across, spanning < COARSE_CELLS gamma cells of ~pi / gamma_samples seen from
    the light; also, in ``check_case``, a visible segment spanning < COARSE_CELLS cells): V of
    whole leaves or slices may be anything in [0, 1] near edges, so only the range is
    guaranteed: returns ``math.inf`` here and ``check_case`` uses ``range_bound``. (Far lights,
    D ~ 1e3: relMSE 0.011 .. 0.021 at 128 .. 256 gamma samples, 7e-5 at 4096.)
    |g| > 0.9: the phase peak is narrower than the 64^2 kernel grid (relMSE 2.1 measured at
    g = -0.99, tests/test_stress.py): <= 3. Rank 1: a separable kernel, no better than the
    signal itself, <= 1 (measured 0.13 at sigma_t D = 47, 5e-6 at rank 4). Rank 2..3:
    kernel approximation, <= 0.1. Otherwise 0.01.
    """
    if (case.gamma_samples < 64 or case.slices < 16 or case.rectification == "resample"
            or SHAPES_SIZE / case.distance * case.gamma_samples / math.pi < COARSE_CELLS):
        return math.inf, COARSE
    if abs(case.g) > 0.9:
        return 3.0, "|g| > 0.9: phase peak narrower than the 64^2 kernel grid"
    if case.rank == 1:
        return 1.0, "rank 1: a separable kernel"
    if case.rank < 4:
        return 0.1, "rank 2..3: kernel approximation"
    return 0.01, "resolved settings"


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


def check_case(case: Case, steps: int = 1024) -> dict:
    """Render ``case`` and check it (module docstring). Returns a JSON-able record: the case,
    ``finite``, ``non_negative``, ``max_iterations`` / ``iteration_bound``, ``unfinished``
    rays, ``relmse_raw`` (in-scatter ``metrics.relmse``, light-core pixels excluded:
    ``core_pixels``), ``relmse`` (the same floored at the unshadowed scale, ``floored_relmse``;
    checked against ``bound``), ``unshadowed_scale``, ``bound``,
    ``reason``, ``ok``, ``failures`` (what failed), ``seconds``."""
    from validation import metrics
    from validation.oracle import render_oracle
    from epi_scatter.pipeline import render
    from epi_scatter.scene import load_scene
    t0 = time.perf_counter()
    setup = load_scene(scene_of(case))
    r = render(setup, settings_of(case))
    rec = {"case": asdict(case), "finite": bool(np.all(np.isfinite(r.image))),
           "non_negative": bool(np.all(r.image >= 0))}
    n = r.stages["rectified"].shape[1] if "rectified" in r.stages else case.gamma_samples
    it = r.stages.get("iterations")
    rec["max_iterations"] = int(it.max()) if it is not None else 0
    rec["iteration_bound"] = 2 * n
    rec["unfinished"] = int(np.sum(r.stages["unfinished"])) if "unfinished" in r.stages else 0
    w = np.asarray(r.parts["rays"].direction, np.float64).T
    to_light = np.subtract(case.light, CAMERA)
    cos_b = w @ to_light / max(np.linalg.norm(to_light), 1e-300)
    core = (np.abs(cos_b) > math.cos(CORE)).reshape(case.height, case.width)
    rec["core_pixels"] = int(core.sum())
    ref = render_oracle(setup, steps=steps, shadow_epsilon=0.0).inscatter
    keep = ~core & np.all(np.isfinite(ref), axis=-1)
    rec["oracle_nonfinite"] = int(np.sum(~np.all(np.isfinite(ref), axis=-1) & ~core))
    rec["bound"], rec["reason"] = error_bound(case)
    rect = r.parts.get("rectified")
    rec["gamma_cells"] = math.inf
    if rect is not None and keep.any():
        span = (r.stages["gamma_max"] - r.stages["gamma_min"]).reshape(core.shape)[keep]
        rec["gamma_cells"] = float(span.min() / rect.dgamma)
        if rec["gamma_cells"] < COARSE_CELLS:
            rec["bound"], rec["reason"] = math.inf, COARSE
    if keep.any() and rec["finite"]:
        rec["relmse_raw"] = metrics.compute("relmse", ref[keep], r.inscatter[keep])
        free = unshadowed_inscatter(case, r.parts["rays"])
        free = np.repeat(free[..., None], 3, axis=-1)        # grey medium and light
        rec["unshadowed_scale"] = _scale(free[keep])
        rec["relmse"] = floored_relmse(ref[keep], r.inscatter[keep], rec["unshadowed_scale"])
        if rec["reason"] == COARSE:
            rec["bound"] = range_bound(ref[keep], free[keep], rec["unshadowed_scale"])
    else:
        rec["relmse_raw"] = rec["relmse"] = 0.0 if rec["finite"] else math.inf
        if rec["reason"] == COARSE:
            rec["bound"] = 0.0
    rec["known_failure"] = known_failure(case)
    fails = [name for name, bad in (
        ("non-finite", not rec["finite"]), ("negative", not rec["non_negative"]),
        ("iterations", rec["max_iterations"] > rec["iteration_bound"]),
        ("unfinished", rec["unfinished"] > 0), ("error", not rec["relmse"] <= rec["bound"]))
        if bad]
    rec["failures"], rec["ok"] = fails, not fails
    rec["seconds"] = time.perf_counter() - t0
    return rec


def run(cases: int, seed: int = 0, progress: bool = True, steps: int = 1024) -> dict:
    """Check ``cases`` random cases (seed ``seed``); the summary ``write_summary`` records."""
    rng = np.random.default_rng(seed)
    records = []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=cases, desc="stress cases", unit="case")
    for _ in range(cases):
        case = random_case(rng)
        try:
            rec = check_case(case, steps)
        except Exception as exc:              # an error is a failure of the case, recorded
            rec = {"case": asdict(case), "ok": False, "failures": ["exception"],
                   "error": f"{type(exc).__name__}: {exc}", "relmse": math.inf}
        records.append(rec)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=sum(not r["ok"] for r in records))
    if bar is not None:
        bar.close()
    return summarise(records, seed)


def _ratio(rec: dict) -> float:
    """Error / bound (0 / 0 = 0)."""
    return rec["relmse"] / rec["bound"] if rec["bound"] > 0 else (0.0 if rec["relmse"] == 0 else math.inf)


def summarise(records: list, seed: int) -> dict:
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
    return {"cases": len(records), "seed": seed,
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
    lines = [f"# Stress summary: {summary['cases']} random cases (seed {summary['seed']})", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    lines += [f"- failed cases: {summary['failed']}, of which labelled known (see "
              f"`validation.stress.known_failure`; {summary['known_cases']} cases carry the "
              f"label): {summary['known_failures']}; exceptions {summary['exceptions']}; non-finite "
              f"images {summary['non_finite']}, negative {summary['negative']}",
              f"- largest tree walk / its bound 2n: {summary['max_iterations_over_bound']:.3g}",
              f"- light-core pixels (within {CORE:g} rad of the light or its antipode, no oracle "
              f"value): {summary['core_pixels']}; other pixels where the oracle is not finite: "
              f"{summary['oracle_nonfinite_pixels']}",
              f"- wall time {summary['seconds']:.0f} s", "",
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
    for extra in summary.get("notes", []):
        lines += ["", extra]
    _atomic_write(base + ".md", "\n".join(lines) + "\n")
    return [base + ".json", base + ".md"]


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (tuple, list)):
        return "(" + ", ".join(_fmt(x) for x in v) + ")"
    return str(v)
