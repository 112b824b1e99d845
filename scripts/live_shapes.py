"""How another loaded scene slows a frame: Dr.Jit traces every live shape of the process in
each symbolic call. Medians of 9 warm frames (Result.timings["total"]) of shafts_point at
256^2 alone, then with sun_forest loaded, then sun_forest with shafts_point loaded and alone.

    .venv/bin/python scripts/live_shapes.py
"""
import gc
import statistics

import epi_scatter  # noqa: F401  (LLVM first)
from epi_scatter import load_scene, render


def median_ms(setup, n: int = 9) -> float:
    render(setup)
    return 1e3 * statistics.median(render(setup).timings["total"] for _ in range(n))


if __name__ == "__main__":
    a = load_scene("mitsuba_scenes/shafts_point.xml", res=256)
    print(f"shafts_point alone: {median_ms(a):.1f} ms")
    b = load_scene("mitsuba_scenes/sun_forest.xml", res=256)
    print(f"shafts_point with sun_forest loaded: {median_ms(a):.1f} ms")
    print(f"sun_forest with shafts_point loaded: {median_ms(b):.1f} ms")
    del a
    gc.collect()
    print(f"sun_forest alone: {median_ms(b):.1f} ms")
