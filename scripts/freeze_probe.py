"""Can a frame be replayed as a Dr.Jit frozen function (``dr.freeze``)? Issue 21's 2 ms 16^2
frame would need the per-frame Python tracing gone, and freezing is Dr.Jit's one way to do
that. This asks the installed Dr.Jit two things and prints the answers as markdown:

1. ``render`` of a 16^2 shafts_point frame inside ``dr.freeze``: recorded, or the error.
2. A frozen function that compresses (``dr.compress``, as the rectification, the walk's
   corrections and the checks do) called on three inputs of different content: how many
   times it was recorded (1: replayed; 3: traced anew every call, nothing saved).

The host reads a frame makes (what 1 trips over) are the "wait calls" of
``python -m validation.profile``.

    PYTHONPATH=. .venv/bin/python scripts/freeze_probe.py > reports/freeze_probe.md
"""
import io
import contextlib

import epi_scatter  # noqa: F401  (LLVM first)
import drjit as dr
import mitsuba as mi
import numpy as np
from epi_scatter import Settings, load_scene, render
from validation.accuracy import scene_path


def frozen_render() -> str:
    """1: the outcome of recording a whole frame."""
    setup = load_scene(scene_path("shafts_point"), res=16)
    render(setup, Settings())                       # warm: kernels compiled

    @dr.freeze
    def frame(x):
        return mi.Float(render(setup, Settings()).image.ravel()) * x
    try:
        frame(mi.Float(1.0))
    except RuntimeError as e:
        cause = e.__cause__ or e
        return f"refused: `{str(cause).splitlines()[0]}`"
    return f"recorded ({frame.n_recordings} recording)"


def compress_recordings(calls: int = 3) -> tuple[int, list[str]]:
    """2: (recordings after ``calls`` calls with different data, Dr.Jit's messages)."""
    @dr.freeze
    def kept(x):
        idx = dr.compress(x > 0.5)
        return dr.sum(dr.gather(mi.Float, x, idx))
    said = io.StringIO()
    for seed in range(calls):
        x = mi.Float(np.random.default_rng(seed).random(1000).astype(np.float32))
        with contextlib.redirect_stderr(said):
            dr.eval(kept(x))
    return kept.n_recordings, sorted({line.strip() for line in said.getvalue().splitlines()
                                      if line.strip()})


def main():
    print(f"# Dr.Jit frozen functions and a frame (Dr.Jit {dr.__version__}, Mitsuba "
          f"{mi.__version__})\n")
    print("`PYTHONPATH=. python scripts/freeze_probe.py` (its docstring says what it asks).\n")
    print(f"1. A whole 16^2 `render` in `dr.freeze`: {frozen_render()}")
    n, said = compress_recordings()
    print(f"2. A frozen function with `dr.compress`, 3 calls on different data: recorded {n} "
          "times" + "".join(f"\n   - Dr.Jit: \"{line}\"" for line in said))


if __name__ == "__main__":
    main()
