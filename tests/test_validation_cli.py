"""``epi-scatter`` (validation.cli): the renderer's command and the validation commands, the
same bad-input handling."""
import os

import pytest

from validation.cli import main

COMMANDS = ("render", "demo", "accuracy", "report", "stress", "reference", "bench", "skips")


def test_every_command_is_listed(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: epi-scatter") and all(c in out for c in COMMANDS)


def test_render_errors_name_the_command(tmp_path, capsys):
    assert main(["render", "missing.xml", "-o", str(tmp_path / "o.exr")]) == 2
    assert "epi-scatter render: error: scene file not found: missing.xml" in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


def test_accuracy_at_another_resolution(tmp_path, capsys):
    """``accuracy --res``: the table at that size (the oracle rendered for it); --res 0 fails."""
    import json
    out = tmp_path / "acc"
    status = main(["accuracy", "--res", "16", "--scenes", "shafts_point", "-o", str(out)])
    doc = json.loads((tmp_path / "acc.json").read_text())
    assert status == (0 if all(r["pass"] for r in doc["rows"]) else 1)   # 1: one missed
    assert doc["command"] == "epi-scatter accuracy --res 16"
    assert [r["resolution"] for r in doc["rows"]] == ["16x16"]
    assert "--res 16" in (tmp_path / "acc.md").read_text()
    assert main(["accuracy", "--res", "0", "-o", str(tmp_path / "bad")]) == 2
    assert "--res 0: must be >= 1" in capsys.readouterr().err
    assert sorted(os.listdir(tmp_path)) == ["acc.json", "acc.md"]


def test_accuracy_and_demo_exit_1_when_a_scene_misses_its_thresholds(tmp_path, capsys):
    """open_fog at its 256^2 passes: exit 0. One slice over shafts_point's fan of thin shafts
    misses the thresholds: the table is written, the scene named, and the exit status is 1;
    the same for ``demo``."""
    assert main(["accuracy", "--scenes", "open_fog", "-o", str(tmp_path / "ok")]) == 0
    out = tmp_path / "acc"
    assert main(["accuracy", "--res", "16", "--scenes", "shafts_point", "--slices", "1",
                 "-o", str(out)]) == 1
    assert "0/1 scenes within their thresholds; over: shafts_point" in capsys.readouterr().out
    assert main(["demo", "--res", "16", "--slices", "1", "--out", str(tmp_path / "demo")]) == 1
    assert "within the scene's thresholds" in capsys.readouterr().out


@pytest.mark.parametrize("command", ["reference", "bench", "skips"])
def test_forwarded_commands_have_their_own_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert "usage: python -m validation." in capsys.readouterr().out
