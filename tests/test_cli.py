"""The command line: every command is listed and answers --help."""

import subprocess
import sys

import pytest

from facecast import cli


def test_top_help_lists_every_command(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for words in cli.COMMANDS:
        assert " ".join(words) in out


@pytest.mark.parametrize("words", sorted(cli.COMMANDS), ids=lambda w: "-".join(w))
def test_every_command_has_help(words, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([*words, "--help"])
    assert exc.value.code == 0
    assert "usage: facecast " + " ".join(words) in capsys.readouterr().out


def test_unknown_command_is_a_clear_error(capsys):
    assert cli.main(["no-such-command"]) == 2
    assert "unknown command 'no-such-command'" in capsys.readouterr().err


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "facecast.cli", "--help"], capture_output=True,
                         text=True, check=True).stdout
    assert "facecast" in out and "demo" in out
