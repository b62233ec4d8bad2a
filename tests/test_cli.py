"""The `ibvs` console script: help, unknown commands, one-line errors."""

import subprocess
import sys

from services import cli


def test_top_level_help_lists_every_command(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert name in out


def test_unknown_command_is_one_line_error(capsys):
    assert cli.main(["no-such-command"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown command" in err[0]


def test_console_script_module_runs():
    out = subprocess.run([sys.executable, "-m", "services.cli", "--help"], capture_output=True,
                         text=True, timeout=60, check=False)
    assert out.returncode == 0 and "commands:" in out.stdout


def test_demo_refuses_bad_arguments_before_starting_anything(capsys, tmp_path):
    for args, expected in ((["--rt-priority", "120"], "--rt-priority 120: must be 0"),
                           (["--initial-error", "50", "0", "0", "0", "0", "0"],
                            "outside the trained volume")):
        assert cli.main(["demo", "--record", str(tmp_path / "d.mcap"), *args]) != 0
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expected in err[0], err
    assert not (tmp_path / "d.mcap").exists()
