"""Where a render's in-scatter error lies, by the visibility check's strata: per bundled scene,
the image's relMSE against the committed oracle reference (``validation.accuracy``'s metric),
the visibility figure the render recorded, and the share of the error on the rays in the
azimuths of shapes between slices (``epipolar.hidden_rays``, and their number), on the rays
whose walk met mixed leaves (the two blended slices disagree; the most of any pass's ``Result.lights
[...].stages["...mixed_leaves"]``), on those with 64 or more, on the 100 worst rays,
and on the rays 0-16, 16-32 and 32-64 pixels from the nearest light's image or antipode; and
the image's P99, the check's scale, on CHECK_RAYS and SCALE_RAYS rays and on all.

    PYTHONPATH=. .venv/bin/python scripts/error_strata.py --resolve-edges false chromatic_back
    PYTHONPATH=. .venv/bin/python scripts/error_strata.py --gamma-samples 256 forward_fog
    PYTHONPATH=. .venv/bin/python scripts/error_strata.py --slice-spacing 16 --gamma-samples 32 \
        sun_behind
"""
import argparse

import epi_scatter  # noqa: F401  (LLVM first)
import numpy as np
import mitsuba as mi
from epi_scatter import Settings, envelope, load_scene, render
from epi_scatter.epipolar import hidden_rays
from validation.accuracy import oracle_images, scene_path
from validation.metrics import RELMSE_EPS


def strata(stem: str, settings: Settings) -> dict:
    """The figures of the module docstring for one scene."""
    setup = load_scene(scene_path(stem))
    r = render(setup, settings)
    ref = oracle_images(setup, stem)[1].reshape(-1, 3)
    ours = np.asarray(r.inscatter, np.float64).reshape(-1, 3)
    S = np.percentile(ref, 99)
    q = (((ours - ref) / S) ** 2 / ((ref / S) ** 2 + RELMSE_EPS)).mean(axis=1)
    mixed = np.zeros(len(q))
    for lr in r.lights.values():
        for k in lr.stages:
            if k.endswith("mixed_leaves"):
                mixed = np.maximum(mixed, np.asarray(lr.stages[k], np.float64).ravel())
    share = lambda sel: float(q[sel].sum() / q.sum()) if q.sum() > 0 else 0.0   # noqa: E731
    side = np.full(len(q), np.inf)
    for lr in r.lights.values():
        for k in lr.stages:
            if k.endswith("beta"):
                b = np.asarray(lr.stages[k], np.float64).ravel()
                side = np.minimum(side, np.minimum(b, np.pi - b) / setup.camera.pixel_angle)
    hidden = np.zeros(len(q), bool)        # in the azimuths of shapes between slices
    for lr in r.lights.values():
        frames = {k[:-len("frame")]: v for k, v in lr.parts.items() if k.endswith("frame")}
        for prefix, frame in frames.items():
            h = hidden_rays(frame, lr.parts[prefix + "slices"], setup.scene,
                            mi.Float(np.asarray(lr.stages[prefix + "alpha"], np.float32).ravel()))
            hidden |= False if h is None else np.asarray(h, bool)
    row = {"relmse": float(q.mean()), "figure": r.parts.get("visibility figure"),
           "rays between slices": float(hidden.sum()), "error on them": share(hidden),
           "mixed rays": float(np.mean(mixed > 0)), "error on those mixed": share(mixed > 0),
           "rays >= 64": float(np.mean(mixed >= 64)), "error on those": share(mixed >= 64),
           "error on the 100 worst": share(np.argsort(-q)[:100])}
    for lo, hi in ((0, 16), (16, 32), (32, 64)):
        row[f"error {lo}-{hi} px"] = share((side >= lo) & (side < hi))
    for count in (envelope.CHECK_RAYS, envelope.SCALE_RAYS):   # the check's scale, sampled
        row[f"image P99 on {count} rays"] = float(np.percentile(
            np.abs(ours[envelope.checked_indices(len(q), count)]), 99))
    row["image P99 on all"] = float(np.percentile(ours, 99))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("--resolve-edges", default="true", choices=["true", "false"])
    ap.add_argument("--gamma-samples", type=int, default=Settings.gamma_samples)
    ap.add_argument("--slice-spacing", type=float, default=Settings.slice_spacing)
    ap.add_argument("--sample-spacing", type=float, default=Settings.sample_spacing)
    a = ap.parse_args()
    settings = Settings(resolve_edges=a.resolve_edges == "true", gamma_samples=a.gamma_samples,
                        slice_spacing=a.slice_spacing, sample_spacing=a.sample_spacing)
    for stem in a.scenes:
        row = strata(stem, settings)
        print(stem, ", ".join(f"{k} {v:.3g}" for k, v in row.items() if v is not None))


if __name__ == "__main__":
    main()
