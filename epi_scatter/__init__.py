"""epi_scatter: epipolar min-max / low-rank single scattering, validated against Mitsuba 3.

Importing the package selects a usable LLVM for Dr.Jit (see ``epi_scatter.llvm``) and, when no
Mitsuba variant is set yet, the ``llvm_ad_rgb`` variant (``EPI_SCATTER_VARIANT`` overrides it,
e.g. ``cuda_ad_rgb``), and registers the Mitsuba integrator ``epipolar``
(``epi_scatter.integrator``) for that variant.
"""
import os

from .llvm import LLVMNotFoundError, select_llvm

select_llvm()

import mitsuba as mi  # noqa: E402  (must follow select_llvm)

if mi.variant() is None:
    mi.set_variant(os.environ.get("EPI_SCATTER_VARIANT", "llvm_ad_rgb"))

__all__ = ["LLVMNotFoundError", "mi"]

from .pipeline import FrameCache, Result, Settings, render  # noqa: E402
from .scene import SceneError, load_scene  # noqa: E402
from . import integrator  # noqa: E402,F401  (registers the "epipolar" Mitsuba integrator)

__all__ += ["FrameCache", "Result", "SceneError", "Settings", "load_scene", "render"]
