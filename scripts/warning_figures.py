"""The figures behind a stress report's false alarms and silent cases, which its JSON records
by name only: each such case of an ``epi-scatter stress`` JSON is drawn again from the
report's seed and family (``stress.FAMILIES``), rendered (``stress.settings_of``), and
printed with the report's relMSE and bound, the raw relMSE (``metrics.relmse`` against the
image's own scale, not floored at the unshadowed one: the promise's metric, which the checks
estimate; the oracle converged as the suite converges it, ``--steps``, default 1024), its
warnings' messages, and the checks' figures as ``pipeline.render`` makes them:
``envelope.table_relmse`` of the passes' "table check"s ("table error"),
``envelope.visibility_relmse`` ("visibility error") and the same against the exact kernel
over the lit parts (``Result.parts["lit figure"]``, "table error" too); each warns above
``envelope.TABLE_RELMSE``.

    PYTHONPATH=. .venv/bin/python scripts/warning_figures.py reports/stress_lamps.json [--steps N]
"""
import json
import sys
from dataclasses import asdict

import epi_scatter  # noqa: F401  (LLVM first)
import mitsuba as mi
import numpy as np
from epi_scatter import envelope
from epi_scatter.pipeline import render
from epi_scatter.scene import load_scene
from validation import metrics
from validation.oracle import load_setup
from validation.stress import FAMILIES, converged_reference, scene_of, settings_of


def figures(r) -> dict:
    """The checks' figures of a render ``r`` (``Result``), by the warning each raises: the
    lights' table checks as ``pipeline.render`` sums them (``envelope.light_checks``), and
    the visibility and lit figures it records (``Result.parts["visibility figure"]``,
    ``["lit figure"]``)."""
    checks = envelope.light_checks([
        (lr.parts, mi.Color3f(*np.asarray(lr.inscatter, np.float32).reshape(-1, 3).T))
        for lr in r.lights.values()])
    return {"table error": envelope.table_relmse(checks),
            "visibility error": r.parts.get("visibility figure", 0.0),
            "table error on the lit parts": r.parts.get("lit figure", 0.0)}


def flagged(summary: dict) -> list:
    """(verdict, record) of the report's false alarms and silent cases (over the bound, no
    warning)."""
    alarms = [("false alarm", w) for w in summary["warned_cases"] if w["verdict"] == "false alarm"]
    return alarms + [("silent", f) for f in summary["failures"] if "error" in f["failures"]]


def raw_relmse(case, r, steps: int) -> float:
    """``metrics.relmse`` of the render ``r``'s in-scatter against the converged oracle."""
    ref = converged_reference(load_setup(scene_of(case)), steps,
                              np.ones((case.height, case.width), bool), 0.0)[0]
    ours = np.asarray(r.inscatter, np.float64).reshape(ref.shape)
    ok = np.all(np.isfinite(ref), axis=-1)
    return float(metrics.relmse(ours[ok], ref[ok]))


def main(path: str, steps: int = 1024) -> None:
    with open(path) as f:
        summary = json.load(f)
    rng = np.random.default_rng(summary["seed"])
    drawn = [FAMILIES[summary["family"]](rng) for _ in range(summary["cases"])]
    index = {json.dumps(asdict(c), sort_keys=True): i for i, c in enumerate(drawn)}
    for verdict, rec in flagged(summary):
        i = index[json.dumps(rec["case"], sort_keys=True)]
        r = render(load_scene(scene_of(drawn[i])), settings_of(drawn[i]))
        figs = ", ".join(f"{k} figure {v:.3g}" for k, v in figures(r).items())
        print(f"case {i}: {verdict}, relMSE {rec['relmse']:.3g} (bound {rec['bound']:.3g}), raw "
              f"{raw_relmse(drawn[i], r, steps):.3g}; {figs}")
        for k, msg in sorted(r.warnings.items()):
            print(f"    {k}: {msg}")
        print(f"    {rec['case']}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[sys.argv.index("--steps") + 1]) if "--steps" in sys.argv
         else 1024)
