"""Where a point light's traced light ray costs (docs/design.md §8): the rectified light rays
of SCENE's default frame at RES (its slices and gamma samples, every ray: no gamma limit),
their directions evaluated first, then traced in one launch (medians of 15, ms and ns per
lane): coherent, incoherent, and coherent with every lane masked off; the share of the
first fan's intervals that ``rectify.free_intervals`` finds free; then one
``rectify.trace_adaptive`` call (taken whatever that share), its wall time and its launches
from Dr.Jit's kernel history (lanes, device ms).

    PYTHONPATH=. python scripts/ray_cost.py SCENE [RES]
"""
import statistics
import sys
import time

import epi_scatter  # noqa: F401  (LLVM first, before drjit)
import drjit as dr
from epi_scatter import load_scene, render
from epi_scatter.rectify import COARSE, free_intervals, light_rays, trace_adaptive
from epi_scatter.shadow_map import trace_distance
from validation.accuracy import scene_path


def median_ms(f, n: int = 15) -> float:
    """Median wall time of ``f()`` (ms), Dr.Jit's queue drained before the clock stops."""
    out = []
    for _ in range(n + 2):
        t = time.perf_counter()
        f()
        dr.sync_thread()
        out.append(1e3 * (time.perf_counter() - t))
    return statistics.median(out[2:])


def main(scene: str, res: int) -> None:
    setup = load_scene(scene_path(scene), res=res)
    parts = render(setup).parts
    frame, slices, rect = parts["frame"], parts["slices"], parts["rectified"]
    n, gr = rect.n_gamma, rect.n_gamma * rect.dgamma
    lanes = slices.count * n
    d, gamma = light_rays(frame, slices, n, gr)
    dr.eval(d, gamma)
    print(f"{scene} {res}^2: {slices.count} slices x {n} = {lanes} light rays, "
          f"{len(setup.scene.shapes())} shapes")
    for name, coherent, active in (("coherent", True, True), ("incoherent", False, True),
                                   ("coherent, every lane masked", True, gamma < 0)):
        ms = median_ms(lambda c=coherent, a=active: dr.eval(
            trace_distance(setup.scene, frame.L, d, a, coherent=c)))
        print(f"  {name:28s} {ms:7.2f} ms  {1e6 * ms / lanes:6.2f} ns/lane")
    C = min(COARSE, n)
    free = free_intervals(setup.scene, frame, slices, rect.dgamma, C, n // C)[0]
    print(f"  free intervals {dr.count(free)[0] / dr.width(free):.2f} of {dr.width(free)}")

    def adaptive():
        return trace_adaptive(setup.scene, frame, slices, n, gr, min_free=0.0)

    ms = median_ms(adaptive)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    traced = adaptive()[1]
    dr.sync_thread()
    history = dr.kernel_history()
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    device = sum(k.get("execution_time", 0.0) for k in history)
    print(f"  trace_adaptive {ms:.2f} ms wall, {traced} rays traced "
          f"({traced / lanes:.1%}), {len(history)} launches, {device:.2f} ms device:")
    for k in history:
        if k.get("execution_time", 0.0) >= 0.01:
            kind, size = str(k["type"]).split(".")[-1], k.get("size", 0)
            print(f"    {kind:18s} {size:8d} lanes {k['execution_time']:6.3f} ms"
                  f"  {1e6 * k['execution_time'] / max(size, 1):6.2f} ns/lane")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 512)
