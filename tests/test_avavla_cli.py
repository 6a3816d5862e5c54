"""The `avavla` entry point: one line per command in --help, and --version."""

from importlib.metadata import version

from avavla.cli import COMMANDS, DESCRIPTIONS, main


def test_help_describes_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for words in COMMANDS:
        assert words in DESCRIPTIONS, f"avavla {' '.join(words)}: add its line to avavla.cli.DESCRIPTIONS"
        assert f"{' '.join(words)}  " in out and DESCRIPTIONS[words] in out


def test_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"avavla {version('avavla')}"
