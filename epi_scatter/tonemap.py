"""The look of a linear image: 8-bit sRGB and PNG, as Mitsuba's ``write_bitmap`` makes them.

``srgb8(image, exposure)``: ``x = image * 2^exposure`` (exposure in stops), NaN -> 0, clipped
to [0, 1], then Mitsuba's own conversion to 8-bit sRGB (``Bitmap.convert``, the sRGB transfer
curve, rounded): at exposure 0 the same pixels as ``mi.util.write_bitmap("x.png", image)``.
``png_bytes`` encodes them with Mitsuba's PNG writer. The CLI's ``-o out.png`` and
``Result._repr_png_`` (Jupyter) both use them; EXR files stay linear.
"""
from __future__ import annotations

import mitsuba as mi
import numpy as np


def srgb8(image, exposure: float = 0.0) -> np.ndarray:
    """HxWx3 uint8 sRGB of the linear HxWx3 ``image`` at ``exposure`` stops (module docstring)."""
    a = np.asarray(image, np.float32)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"srgb8: want an HxWx3 image, got shape {a.shape}")
    if not np.isfinite(exposure):
        raise ValueError(f"exposure {exposure}: must be a finite number of stops")
    x = np.clip(np.nan_to_num(a * np.float32(2.0 ** exposure), nan=0.0), 0.0, 1.0)
    bitmap = mi.Bitmap(np.ascontiguousarray(x, np.float32), mi.Bitmap.PixelFormat.RGB)
    return np.array(bitmap.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.UInt8, True),
                    copy=True).reshape(a.shape)


def png_bytes(image, exposure: float = 0.0) -> bytes:
    """PNG file contents of ``srgb8(image, exposure)``."""
    bitmap = mi.Bitmap(srgb8(image, exposure), mi.Bitmap.PixelFormat.RGB)
    stream = mi.MemoryStream()
    bitmap.write(stream, mi.Bitmap.FileFormat.PNG)
    stream.seek(0)
    return bytes(stream.read(stream.size()))
