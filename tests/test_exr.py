"""EXR round trip and atomic writes."""
import os

import numpy as np
import pytest

from epi_scatter.exr import read_exr, read_exr_header, write_exr


@pytest.mark.parametrize("shape", [(5, 7, 3), (4, 6), (3, 2, 1)])
def test_round_trip_is_exact(tmp_path, shape):
    rng = np.random.default_rng(1)
    img = (rng.standard_normal(shape) * 1e3).astype(np.float32)
    img.flat[0] = np.inf
    p = tmp_path / "a.exr"
    write_exr(p, img, spp=7)
    back = read_exr(p)
    expect = img if img.ndim == 3 else img[..., None]
    np.testing.assert_array_equal(back, expect)
    assert read_exr_header(p)["spp"] == "7"


def test_bad_shape_leaves_no_file(tmp_path):
    with pytest.raises(ValueError, match="HxW"):
        write_exr(tmp_path / "b.exr", np.zeros((2, 2, 2)))
    assert os.listdir(tmp_path) == []


def test_missing_file_is_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="EXR file not found"):
        read_exr(tmp_path / "nope.exr")


def test_half_round_trip_within_half_precision(tmp_path):
    img = np.random.default_rng(2).uniform(1e-3, 100, (6, 5, 3)).astype(np.float32)
    p = tmp_path / "h.exr"
    write_exr(p, img, half=True)
    np.testing.assert_allclose(read_exr(p), img, rtol=2.0 ** -11)
    with pytest.raises(ValueError, match="half-float range"):
        write_exr(tmp_path / "big.exr", img * 1e4, half=True)


def test_written_files_have_an_ordinary_mode(tmp_path):
    """Not mkstemp's 0600: readable by the other users of a shared machine (umask applied)."""
    import stat
    path = tmp_path / "x.exr"
    write_exr(path, np.zeros((2, 2, 3), np.float32))
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o666 & ~mask
