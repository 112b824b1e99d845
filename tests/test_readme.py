"""Every Python block of README.md runs (the scenes at a small size), so that the examples a
reader copies cannot rot: the plugin example, the notebook comparison with volpath, the API
and the stage-by-stage snippet, each in a fresh namespace in a temporary folder."""
import re
from pathlib import Path

import matplotlib
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
BLOCKS = re.findall(r"^```python\n(.*?)^```$", (ROOT / "README.md").read_text(), re.S | re.M)
SMALL = {'res="256"': 'res="24"', "spp=1024": "spp=16"}   # the notebook's volpath, 256^2


def test_readme_has_the_examples():
    text = "\n".join(BLOCKS)
    assert len(BLOCKS) >= 4 and 'mi.load_dict({"type": "epipolar"' in text
    assert all(k in text for k in SMALL)


@pytest.mark.parametrize("code", BLOCKS, ids=[f"block{i}" for i in range(len(BLOCKS))])
def test_readme_block_runs(code, tmp_path, monkeypatch):
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    (tmp_path / "mitsuba_scenes").symlink_to(ROOT / "mitsuba_scenes")
    monkeypatch.chdir(tmp_path)
    for big, small in SMALL.items():
        code = code.replace(big, small)
    ns = {}
    try:
        exec(compile(code, "README.md", "exec"), ns)
    finally:
        plt.close("all")
    if "fig" in ns:                        # the notebook: both images and the difference
        assert ns["volpath"].shape == ns["ours"].shape == (24, 24, 3)
        assert "relMSE" in ns["ax"][2].get_title() and np.isfinite(ns["error"]).all()
    if "image" in ns:                      # the plugin's tensor, the stages' image
        a = np.asarray(ns["image"])
        assert a.ndim == 3 and a.shape[2] == 3 and np.isfinite(a).all() and a.max() > 0
