"""Where a render's in-scatter error lies, by the visibility check's strata: per bundled scene,
the image's relMSE against the committed oracle reference (``validation.accuracy``'s metric),
the visibility figure the render recorded, and the share of the error on the rays whose walk
met mixed leaves (the two blended slices disagree; ``Result.lights[...].stages
["mixed_leaves"]`` summed over the lights), on those with 64 or more, and on the 100 worst
rays.

    PYTHONPATH=. .venv/bin/python scripts/error_strata.py --resolve-edges false chromatic_back
"""
import argparse

import epi_scatter  # noqa: F401  (LLVM first)
import numpy as np
from epi_scatter import Settings, load_scene, render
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
    mixed = sum((np.asarray(lr.stages["mixed_leaves"]).ravel() for lr in r.lights.values()
                 if "mixed_leaves" in lr.stages), np.zeros(len(q)))
    share = lambda sel: float(q[sel].sum() / q.sum()) if q.sum() > 0 else 0.0   # noqa: E731
    return {"relmse": float(q.mean()), "figure": r.parts.get("visibility figure"),
            "mixed rays": float(np.mean(mixed > 0)), "error on them": share(mixed > 0),
            "rays >= 64": float(np.mean(mixed >= 64)), "error on those": share(mixed >= 64),
            "error on the 100 worst": share(np.argsort(-q)[:100])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("--resolve-edges", default="true", choices=["true", "false"])
    a = ap.parse_args()
    settings = Settings(resolve_edges=a.resolve_edges == "true")
    for stem in a.scenes:
        row = strata(stem, settings)
        print(stem, ", ".join(f"{k} {v:.3g}" for k, v in row.items() if v is not None))


if __name__ == "__main__":
    main()
