"""Command line of the renderer: outputs on success; clear message, exit code 2 and no output
on bad input; no module of epi_scatter imports validation."""
import ast
import dataclasses
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import epi_scatter
from epi_scatter.cli import main
from epi_scatter.exr import read_exr

SCENE = os.path.join(os.path.dirname(__file__), "..", "mitsuba_scenes", "spot_window.xml")


def test_render_writes_exr_and_stages(tmp_path, capsys):
    out, stages = tmp_path / "o.exr", tmp_path / "stages"
    assert main(["render", SCENE, "--res", "16", "-o", str(out), "--dump-stages", str(stages),
                 "--gamma-samples", "256", "--kernel-grid", "32x32"]) == 0
    assert read_exr(out).shape == (16, 16, 3)
    files = os.listdir(stages)
    assert {"image.exr", "rectified.exr", "lowrank_tables.png", "result.json"} <= set(files)
    dot = [f for f in files if f.endswith(".dot")]
    assert len(dot) == 1 and "digraph" in (stages / dot[0]).read_text()
    assert "time per stage" in capsys.readouterr().out


def test_png_is_srgb_at_the_exposure_exr_linear(tmp_path):
    """``-o x.png``: Mitsuba's 8-bit sRGB of the linear image (the EXR of the same render)
    times 2^exposure, the pixels of ``mi.util.write_bitmap``; ordinary file permissions."""
    import mitsuba as mi
    exr, png, ins = tmp_path / "o.exr", tmp_path / "o.png", tmp_path / "ins.png"
    args = ["render", SCENE, "--res", "12"]
    assert main(args + ["-o", str(exr)]) == 0
    assert main(args + ["-o", str(png), "--inscatter", str(ins), "--exposure", "-1.5"]) == 0
    linear = read_exr(exr)
    mi.util.write_bitmap(str(tmp_path / "ref.png"), linear * 2 ** -1.5, write_async=False)
    got = np.array(mi.Bitmap(str(png)))
    assert got.dtype == np.uint8 and got.shape == (12, 12, 3) and got.max() > 0
    np.testing.assert_array_equal(got, np.array(mi.Bitmap(str(tmp_path / "ref.png"))))
    assert np.array(mi.Bitmap(str(ins))).shape == (12, 12, 3)
    mask = os.umask(0)
    os.umask(mask)
    assert all(os.stat(p).st_mode & 0o777 == 0o666 & ~mask for p in (exr, png, ins))


TWO_LAMPS = """<scene version="3.0.0">
  <medium type="homogeneous" id="fog"><float name="sigma_t" value="0.2"/></medium>
  <sensor type="perspective"><float name="fov" value="50"/><ref id="fog"/>
    <transform name="to_world"><lookat origin="0, 1, 5" target="0, 0, 0" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="16"/>
    </film></sensor>
  <emitter type="point" id="bulb"><point name="position" x="1" y="2" z="0"/>
    <rgb name="intensity" value="5"/></emitter>
  <emitter type="spot" id="lamp"><float name="cutoff_angle" value="30"/>
    <transform name="to_world"><lookat origin="-1, 2, 0" target="0, 0, 0" up="0, 0, 1"/></transform>
    <rgb name="intensity" value="20"/></emitter>
  {extra}
  <shape type="sphere"><float name="radius" value="0.5"/><bsdf type="diffuse"/></shape>
</scene>"""


def test_two_lights_dump_one_folder_each(tmp_path, capsys):
    """A scene with two lights: each light's stages in its subfolder."""
    scene, out, stages = tmp_path / "s.xml", tmp_path / "o.exr", tmp_path / "stages"
    scene.write_text(TWO_LAMPS.format(extra=""))
    assert main(["render", str(scene), "-o", str(out), "--dump-stages", str(stages)]) == 0
    files = set(os.listdir(stages))
    assert {"image.exr", "result.json", "bulb", "lamp"} <= files
    for lamp in ("bulb", "lamp"):
        assert {"rectified.exr", "lowrank_tables.png"} <= set(os.listdir(stages / lamp))


def test_unsupported_emitters_ignored_on_request(tmp_path, capsys):
    """An environment light: refused by name (exit 2), or with ``--unsupported-emitters
    ignore`` rendered without it and named on stderr (exit 0)."""
    scene, out = tmp_path / "s.xml", tmp_path / "o.exr"
    scene.write_text(TWO_LAMPS.format(extra='<emitter type="constant" id="sky"/>'))
    assert main(["render", str(scene), "-o", str(out)]) == 2
    assert "emitter 'sky' is a ConstantBackgroundEmitter" in capsys.readouterr().err
    assert not out.exists()
    assert main(["render", str(scene), "-o", str(out), "--unsupported-emitters", "ignore"]) == 0
    err = capsys.readouterr().err
    assert "warning, ignored emitters: 'sky' (ConstantBackgroundEmitter) not rendered" in err
    assert out.exists()
    strict = tmp_path / "strict.exr"        # --strict: a warning is exit 3, the image written
    assert main(["render", str(scene), "-o", str(strict), "--unsupported-emitters", "ignore",
                 "--strict"]) == 3
    assert "warning, ignored emitters" in capsys.readouterr().err and strict.exists()
    scene.write_text(TWO_LAMPS.format(extra=""))     # no warning: --strict changes nothing
    assert main(["render", str(scene), "-o", str(strict), "--strict"]) == 0


@pytest.mark.parametrize("args, message", [
    (["render", "missing.xml", "-o", "{out}"], "scene file not found: missing.xml"),
    (["render", SCENE, "-o", "{out}", "--slices", "0"], "Settings.slices=0"),
    (["render", SCENE, "-o", "{out}", "--rank", "65"], "Settings.rank=65: must be in 1..64"),
    (["render", SCENE, "-o", "{out}", "--rectification", "magic"], "supported: trace, resample"),
    (["render", SCENE, "-o", "{out}", "--kernel-grid", "big"], "expected e.g. 64x64"),
    (["render", SCENE, "-o", "{out}", "--rectify-step", "3"], "Settings.rectify_step=3"),
    (["render", SCENE, "-o", "{out}.jpg"], "-o {out}.jpg: the output must be an .exr file "
                                           "(linear) or a .png file (sRGB, --exposure)"),
    (["render", SCENE, "-o", "{out}", "--inscatter", "{out}.tif"], "--inscatter {out}.tif: "),
    (["render", SCENE, "-o", "{out}", "--exposure", "1"], "--exposure 1.0: applies to .png "
                                                         "outputs only"),
    (["render", SCENE, "-o", "{out}.png", "--exposure", "nan"], "must be a finite number"),
])
def test_bad_input_is_clear_and_writes_nothing(tmp_path, capsys, args, message):
    out = str(tmp_path / "o.exr")
    assert main([a.replace("{out}", out) for a in args] + ["--res", "8"]) == 2
    assert message.replace("{out}", out) in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


def test_res_resizes_a_film_without_res(tmp_path):
    """``--res`` on a film of fixed size (no ``$res``): RES wide, the height in proportion."""
    scene = tmp_path / "fixed.xml"
    scene.write_text(TWO_LAMPS.format(extra="").replace('"height" value="16"',
                                                        '"height" value="12"'))
    assert main(["render", str(scene), "--res", "8", "-o", str(tmp_path / "o.exr")]) == 0
    assert read_exr(tmp_path / "o.exr").shape == (6, 8, 3)


def test_res_0_is_refused(tmp_path, capsys):
    """``--res 0`` is an error, not the scene's own size."""
    assert main(["render", SCENE, "--res", "0", "-o", str(tmp_path / "o.exr")]) == 2
    assert "--res 0: must be >= 1 pixel" in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("where, message", [
    ("parent", "{tmp}/afile is a file, not a folder"),
    ("dump", "--dump-stages {tmp}/afile: is a file; expected a folder"),
    ("folder", "-o {tmp}/adir: is a folder; expected a file"),
])
def test_outputs_are_checked_before_the_render(tmp_path, capsys, where, message):
    """An output that cannot be written fails at once (exit 2) naming the path given, and
    nothing is written (the EXR is not written before a bad --dump-stages fails)."""
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    out = {"parent": tmp_path / "afile" / "o.exr", "dump": tmp_path / "o.exr",
           "folder": tmp_path / "adir"}[where]
    extra = ["--dump-stages", str(tmp_path / "afile")] if where == "dump" else []
    if where == "folder":
        out = tmp_path / "adir.exr"
        (tmp_path / "adir.exr").mkdir()
        message = "-o {tmp}/adir.exr: is a folder; expected a file"
    assert main(["render", SCENE, "--res", "8", "-o", str(out), *extra]) == 2
    assert message.format(tmp=tmp_path) in capsys.readouterr().err
    assert sorted(os.listdir(tmp_path)) == sorted(["afile", "adir"] + (
        ["adir.exr"] if where == "folder" else []))


def test_boolean_settings_parse_false(tmp_path):
    """--resolve-edges false must give False (bool("false") is True)."""
    from epi_scatter.cli import _boolean
    assert _boolean("false") is False and _boolean("True") is True and _boolean("0") is False
    out = tmp_path / "o.exr"
    with pytest.raises(SystemExit):
        main(["render", SCENE, "--res", "8", "-o", str(out), "--resolve-edges", "maybe"])
    assert not out.exists()


def test_preset_then_flags(tmp_path, capsys):
    """--preset gives the preset's fields over the base (the scene's settings), the flags
    override both; an unknown preset is refused by name, listing the supported ones."""
    from epi_scatter import Settings
    from epi_scatter.cli import parser, settings_from_args
    ap = parser()[0]
    args = ap.parse_args(["render", SCENE, "-o", "x.exr", "--preset", "draft",
                          "--sample-spacing", "5"])
    base = Settings(subpixels=2)
    got = settings_from_args(args, base)
    assert got == dataclasses.replace(Settings.preset("draft", base), sample_spacing=5.0)
    assert got.subpixels == 2 and settings_from_args(ap.parse_args(
        ["render", SCENE, "-o", "x.exr"])) == Settings()
    out = tmp_path / "o.exr"
    with pytest.raises(SystemExit):
        main(["render", SCENE, "--res", "8", "-o", str(out), "--preset", "fast"])
    err = capsys.readouterr().err
    assert "--preset: invalid choice: 'fast'" in err and "'draft', 'standard', 'reference'" in err
    assert not out.exists()


def test_renderer_does_not_import_validation():
    """Importing every module of epi_scatter (cli included) loads no validation module, and no
    epi_scatter source imports one, not even inside a function."""
    package = pathlib.Path(epi_scatter.__file__).parent
    code = ("import pkgutil, sys, epi_scatter\n"
            "for m in pkgutil.walk_packages(epi_scatter.__path__, 'epi_scatter.'):\n"
            "    __import__(m.name)\n"
            "print(sorted(n for n in sys.modules if n.split('.')[0] == 'validation'))")
    p = subprocess.run([sys.executable, "-c", code], cwd=package.parent, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.strip() == "[]", p.stdout + p.stderr
    for path in package.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not [n for n in names if n.split(".")[0] == "validation"], f"{path}:{node.lineno}"
