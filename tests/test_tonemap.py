"""The look of an image (epi_scatter/tonemap.py): Mitsuba's own 8-bit sRGB and PNG, for the
CLI's PNG output and ``Result._repr_png_`` (Jupyter)."""

import mitsuba as mi
import numpy as np
import pytest

import epi_scatter
from conftest import camera_dict, floor_dict, point_light, scene_dict
from epi_scatter.tonemap import png_bytes, srgb8


def test_srgb8_is_write_bitmaps_png(tmp_path):
    """At exposure 0 the pixels of ``mi.util.write_bitmap("x.png", image)``; an exposure of s
    stops is the image times 2^s; NaN is black, negatives black, above 1 white."""
    rng = np.random.default_rng(0)
    image = (rng.random((9, 11, 3)) * 1.6 - 0.2).astype(np.float32)
    for stops in (0.0, 1.0, -2.5):
        path = str(tmp_path / f"ref{stops}.png")
        mi.util.write_bitmap(path, image * np.float32(2 ** stops), write_async=False)
        np.testing.assert_array_equal(srgb8(image, stops), np.array(mi.Bitmap(path)))
    odd = np.array([[[np.nan, -1.0, 7.0]]], np.float32)
    np.testing.assert_array_equal(srgb8(odd), [[[0, 0, 255]]])
    with pytest.raises(ValueError, match=r"want an HxWx3 image, got shape \(4, 4\)"):
        srgb8(np.zeros((4, 4)))


def test_png_bytes_decode_to_srgb8():
    image = np.linspace(0, 1, 5 * 4 * 3, dtype=np.float32).reshape(5, 4, 3)
    data = png_bytes(image, 0.5)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    decoded = np.array(mi.Bitmap(_stream(data)))
    np.testing.assert_array_equal(decoded, srgb8(image, 0.5))


def _stream(data: bytes):
    s = mi.MemoryStream()
    s.write(data)
    s.seek(0)
    return s


def test_result_shows_itself_as_its_png():
    """Jupyter's display protocol: ``Result._repr_png_`` is the PNG of the image at exposure 0."""
    r = epi_scatter.render(scene_dict(camera_dict((0, 1, 4), (0, 0.5, 0), width=10, height=7),
                                      point_light((0, 2, 0)), floor=floor_dict()))
    assert r._repr_png_() == png_bytes(r.image)
    assert np.array(mi.Bitmap(_stream(r._repr_png_()))).shape == (7, 10, 3)
