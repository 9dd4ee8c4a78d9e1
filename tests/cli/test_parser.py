"""The `httm-vggt` parser assembled from its command modules, and the options and checks they share
(httm_jax.cli.common): no model is built here."""
import pathlib
import subprocess
import sys

import pytest

from httm_jax import cli
from httm_jax.cli import common
from httm_jax.ops.config import MERGE_NAMES

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _strip(s):
    return " ".join(s.split())


def _commands() -> dict:
    """{command name: its subparser}."""
    return next(a for a in cli.build_parser()._actions if a.dest == "command").choices


def _option(command: str, dest: str):
    return next(a for a in _commands()[command]._actions if a.dest == dest)


def test_every_command_module_adds_its_parser_and_runs():
    commands = _commands()
    assert list(commands) == list(cli.COMMANDS) == ["reconstruct", "view", "eval", "eval-dataset", "bench", "study"]
    for name, module in cli.COMMANDS.items():
        assert commands[name].get_default("func") is module.run, name


@pytest.mark.parametrize("command", list(cli.COMMANDS))
def test_help_of_every_command(command, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([command, "--help"])
    assert e.value.code == 0
    assert f"usage: httm-vggt {command}" in capsys.readouterr().out


def test_shared_options_are_checked_the_same_everywhere(tmp_path, capsys):
    for argv, needle in ((["bench", "--repeats", "0"], "--repeats 0 must be >= 1 (timed runs after the compiling one)"),
                         (["study", "--repeats", "0", "--out", str(tmp_path / "s.json")],
                          "--repeats 0 must be >= 1 (timed attention calls per setting)"),
                         (["bench", "--height", "30"], "--height 30 must be a positive multiple of 14 (the patch size)"),
                         (["bench", "--width", "0"], "--width 0 must be a positive multiple of 14"),
                         (["study", "--width", "13", "--out", str(tmp_path / "s.json")],
                          "--width 13 must be a positive multiple of 14")):
        assert cli.main(argv) == 1, argv
        err = _strip(capsys.readouterr().err)
        assert f"httm-vggt {argv[0]}: error: {needle}" in err, err
    for cmd in ("reconstruct", "study", "eval-dataset"):
        assert _option(cmd, "seed").type is common._seed, cmd


def test_merge_names_come_from_the_registry():
    assert set(_option("reconstruct", "merge").choices) == {*MERGE_NAMES, "none"}   # none: README's dense
    assert tuple(_option("eval-dataset", "method").choices) == MERGE_NAMES
    assert _option("bench", "merge").default == ",".join(MERGE_NAMES)


@pytest.mark.slow
def test_python_dash_m_runs_the_command():
    r = subprocess.run([sys.executable, "-m", "httm_jax.cli", "--version"], cwd=ROOT, capture_output=True,
                       text=True, env={"PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"},
                       timeout=120)
    assert r.returncode == 0 and r.stdout.startswith("httm-vggt "), r.stderr[-2000:]
