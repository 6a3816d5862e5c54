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


def test_no_progress_also_silences_the_loaded_libraries_bars(monkeypatch, capsys):
    import os

    import pytest

    monkeypatch.setenv("HF_HUB_DISABLE_PROGRESS_BARS", "")  # records the variable, so the test's change is undone
    monkeypatch.delenv("HF_HUB_DISABLE_PROGRESS_BARS")
    with pytest.raises(SystemExit):
        main(["compare", "--help"])
    assert "HF_HUB_DISABLE_PROGRESS_BARS" not in os.environ
    with pytest.raises(SystemExit):
        main(["eval", "--no-progress", "--help"])
    assert os.environ["HF_HUB_DISABLE_PROGRESS_BARS"] == "1"  # transformers' "Loading weights" bar reads it
