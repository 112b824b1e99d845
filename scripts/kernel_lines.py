"""Which line of epi_scatter launched each kernel of a warm frame, and its device time.

`python -m validation.profile` splits a frame by stage. This goes one step further: it wraps
the Dr.Jit calls that launch or wait (``dr.eval``, ``dr.compress``, the reductions, ...),
reads ``dr.kernel_history()`` after each one, and charges every kernel it finds to the three
innermost epi_scatter frames of the call. It prints the mean device time per frame of the
largest entries: milliseconds, launches per frame, where, the Dr.Jit call, kernel type and
size.

    PYTHONPATH=. .venv/bin/python scripts/kernel_lines.py sun_forest --res 512
    PYTHONPATH=. .venv/bin/python scripts/kernel_lines.py sun_behind --res 256 \\
        --settings '{"slice_spacing": 4, "gamma_samples": 64}'
"""
import argparse
import collections
import json
import traceback

import epi_scatter  # noqa: F401  (LLVM first)
import drjit as dr
from epi_scatter import Settings, load_scene, render
from validation.accuracy import scene_path

#: the Dr.Jit calls after which launched kernels are read (the ones the renderer calls)
CALLS = ("eval", "compress", "count", "max", "min", "sum", "any", "all", "prefix_sum",
         "block_sum", "block_reduce", "sync_thread")


def where() -> str:
    """The three innermost epi_scatter frames of the caller, innermost first."""
    frames = [f for f in traceback.extract_stack()[:-2] if "epi_scatter" in f.filename]
    return " <- ".join(f"{f.filename.rsplit('/', 1)[-1]}:{f.lineno}" for f in frames[-3:][::-1])


def kernel_lines(setup, settings: Settings, frames: int) -> dict:
    """``{(where, call, type, size): [ms per frame, launches per frame]}`` over ``frames``
    warm renders."""
    for _ in range(3):
        render(setup, settings)                  # warm: compiled, caches filled
    rows = collections.defaultdict(lambda: [0.0, 0.0])
    originals = {name: getattr(dr, name) for name in CALLS}

    def wrapped(name, f):
        def call(*args, **kwargs):
            out = f(*args, **kwargs)
            for k in dr.kernel_history():
                row = rows[(where(), name, k["type"].name, k.get("size", 0))]
                row[0] += k.get("execution_time", 0.0) / frames
                row[1] += 1 / frames
            return out
        return call
    try:
        for name, f in originals.items():
            setattr(dr, name, wrapped(name, f))
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        dr.kernel_history()
        for _ in range(frames):
            render(setup, settings)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
        for name, f in originals.items():
            setattr(dr, name, f)
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene", help="a bundled scene's stem or an XML path")
    p.add_argument("--res", type=int, default=256)
    p.add_argument("--settings", default="{}", help="Settings fields as JSON")
    p.add_argument("--frames", type=int, default=5)
    p.add_argument("--top", type=int, default=25)
    a = p.parse_args()
    setup = load_scene(a.scene if a.scene.endswith(".xml") else scene_path(a.scene), res=a.res)
    rows = kernel_lines(setup, Settings(**json.loads(a.settings)), a.frames)
    print(f"{a.scene} at {a.res}^2, {a.settings}: {sum(r[0] for r in rows.values()):.2f} ms of "
          f"device time per frame (mean of {a.frames} warm frames)")
    for key in sorted(rows, key=lambda k: -rows[k][0])[:a.top]:
        ms, n = rows[key]
        print(f"{ms:7.2f} ms {n:4.0f}x  {key[0]}  [{key[1]}] {key[2]} {key[3]}")


if __name__ == "__main__":
    main()
