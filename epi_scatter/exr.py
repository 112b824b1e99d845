"""EXR input/output of linear HDR images (HxWxC float32), written atomically."""
from __future__ import annotations

import os
import tempfile

import numpy as np
import OpenEXR

CHANNELS = {1: ("Y",), 3: ("R", "G", "B")}


def write_exr(path, image, half: bool = False, **header) -> None:
    """Write an HxW or HxWx{1,3} float image; extra ``header`` items become string attributes.

    ``half``: 16-bit floats (relative precision 2^-11 = 4.9e-4, largest 65504), half the
    size; for references whose noise or tolerance is far above that. The file appears only
    when complete (temporary file in the same folder, then rename).
    """
    img = np.asarray(image, dtype=np.float32)
    if half and not np.all(np.abs(img[np.isfinite(img)]) <= 65504):
        raise ValueError(f"write_exr({path}, half=True): values beyond the half-float range")
    if half:
        img = img.astype(np.float16)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[2] not in CHANNELS:
        raise ValueError(f"write_exr({path}): want HxW, HxWx1 or HxWx3, got shape {img.shape}")
    names = CHANNELS[img.shape[2]]
    channels = {n: np.ascontiguousarray(img[..., i]) for i, n in enumerate(names)}
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    hdr.update({k: str(v) for k, v in header.items()})
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".exr", dir=folder)
    os.close(fd)
    try:
        with OpenEXR.File(hdr, channels) as f:
            f.write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())        # mkstemp's 0600: an ordinary file's mode
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def read_exr(path) -> np.ndarray:
    """Read an EXR as HxWx3 (RGB) or HxWx1 float32 array."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"EXR file not found: {path}")
    with OpenEXR.File(str(path), separate_channels=True) as f:
        ch = f.channels()
        for names in (("R", "G", "B"), ("Y",)):
            if all(n in ch for n in names):
                return np.stack([np.asarray(ch[n].pixels, dtype=np.float32) for n in names], -1)
    raise ValueError(f"{path}: expected channels R,G,B or Y, found {sorted(ch)}")


def read_exr_header(path) -> dict:
    """String attributes of an EXR header (those written by ``write_exr``)."""
    with OpenEXR.File(str(path)) as f:
        return {k: v for k, v in f.header().items() if isinstance(v, str)}
