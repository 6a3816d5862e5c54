"""`avavla train` on tyro (issue 13): every field in --help with its default, --print-config, config files
by path, presets, the compact --set form, and nearest-name suggestions for unknown fields."""

import dataclasses
import json
import re

import pytest

from avavla.data import make_synthetic_dataset
from avavla.training.cli import cli_main
from avavla.training.config import TrainConfig


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_synthetic_dataset(tmp_path_factory.mktemp("data") / "ds", episodes_per_task=3, image_size=32)


def _dotted(obj, prefix=""):
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from _dotted(value, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}"


def _help(capsys, monkeypatch, *argv) -> dict[str, str]:
    """{flag line: its help text, wrapped lines joined} from `avavla train ... --help`."""
    monkeypatch.setenv("COLUMNS", "120")  # one column of option boxes (wider terminals get several)
    with pytest.raises(SystemExit) as exit_:
        cli_main([*argv, "--help"])
    assert exit_.value.code == 0
    entries: dict[str, str] = {}
    for raw in capsys.readouterr().out.splitlines():  # boxed on a terminal, plain when captured
        body = raw.strip("│")
        indent, line = len(body) - len(body.lstrip()), body.strip()
        if line.startswith("--") and indent < 4:
            flag, _, text = line.partition("  ")
            entries[flag] = text.strip()
        elif entries and indent > 4 and line:  # wrapped help text: beside its flag or on the lines below it
            entries[flag] = f"{entries[flag]} {line}".strip()
    return entries


def _printed(capsys, *argv) -> dict:
    assert cli_main([*argv, "--print-config"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("policy", ["ava", "cot"])
def test_help_lists_every_field_with_its_default_and_doc(capsys, monkeypatch, policy):
    entries = _help(capsys, monkeypatch, "--preset", "tiny", "--policy", policy)
    for key in _dotted(TrainConfig.preset_config("tiny").with_policy(policy)):
        flag = "--" + key.replace("_", "-")
        found = [f for f in entries if any(re.match(rf"{re.escape(flag)}( |$)", a) for a in f.split(", "))]
        assert found, f"{flag} missing from --help"
        text = entries[found[0]]
        assert re.fullmatch(r".*[a-z]{3}.* \(default: .*\)", text), f"{flag}: no doc or no default: {text!r}"
    assert entries["--bc.steps INT"] == "optimiser steps (default: 6)"  # the tiny preset's values
    assert "--out STR, --out-dir STR" in entries


def test_print_config_matches_the_runs_train_config(dataset, tmp_path, capsys):
    argv = [
        "--preset",
        "tiny",
        "--stage",
        "bc",
        "--out",
        str(tmp_path / "run"),
        "--no-progress",
        "--set",
        f"data.root={dataset}",
        "--set",
        "model.image_size=32",
        "--model.cnn-channels",
        "8",
        "16",
        "--bc.steps",
        "2",
    ]
    assert cli_main(argv) == 0
    capsys.readouterr()
    saved = json.loads((tmp_path / "run" / "train_config.json").read_text())
    assert _printed(capsys, *argv) == saved
    assert _printed(capsys, "--config", str(tmp_path / "run" / "train_config.json")) == saved  # reloads as is


def test_set_is_the_compact_form_and_flags_apply_after_it(capsys):
    got = _printed(
        capsys,
        "--preset",
        "tiny",
        "--set",
        "bc.steps=3",
        "--set",
        'model.cameras=["corner2","topview"]',
        "--set",
        "model.text_path=null",
        "--set",
        "bc.lr=0.01",
        "--bc.lr",
        "0.02",
        "--out",
        "runs/x",
    )
    assert got["bc"]["steps"] == 3 and got["model"]["cameras"] == ["corner2", "topview"]
    assert got["model"]["text_path"] is None and got["bc"]["lr"] == 0.02 and got["out_dir"] == "runs/x"
    assert got == _printed(
        capsys,
        "--preset",
        "tiny",
        "--bc.steps",
        "3",
        "--model.cameras",
        "corner2",
        "topview",
        "--model.text-path",
        "None",
        "--bc.lr",
        "0.02",
        "--out-dir",
        "runs/x",
    )


def test_a_config_file_by_path_over_its_preset(tmp_path, capsys):
    path = tmp_path / "recipe.json"
    path.write_text(json.dumps({"preset": "tiny", "suite": "push-v3", "bc": {"steps": 11}}))
    got = _printed(capsys, "--config", str(path), "--warmup.steps", "5")
    tiny = json.loads(json.dumps(TrainConfig.preset_config("tiny").to_dict()))
    assert got["suite"] == "push-v3" and got["bc"]["steps"] == 11 and got["warmup"]["steps"] == 5
    assert got["model"] == tiny["model"] and got["preset"] == "tiny"
    with pytest.raises(SystemExit, match="names preset 'tiny'"):
        cli_main(["--config", str(path), "--preset", "paper", "--print-config"])
    with pytest.raises(SystemExit, match="^avavla train: --config .*nope.json: No such file or directory$"):
        cli_main(["--config", str(tmp_path / "nope.json")])


def test_presets_by_name_and_the_cot_policy(capsys):
    assert _printed(capsys, "--preset", "paper")["model"]["d_model"] == 768
    cot = _printed(capsys, "--preset", "tiny", "--policy", "cot", "--model.decoder-layers", "3")
    assert cot["model"]["policy"] == "cot" and cot["model"]["decoder_layers"] == 3
    with pytest.raises(SystemExit, match="did you mean 'paper'"):
        cli_main(["--preset", "pappr", "--print-config"])


def test_an_unknown_field_suggests_the_nearest_name(capsys):
    with pytest.raises(SystemExit, match="did you mean 'bc.steps'"):
        cli_main(["--set", "bc.stpes=3", "--print-config"])
    with pytest.raises(SystemExit) as exit_:
        cli_main(["--bc.stpes", "3", "--print-config"])
    assert exit_.value.code == 2 and "--bc.steps" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:  # a value __post_init__ refuses, with the values named
        cli_main(["--model.n-action-steps", "9", "--print-config"])
    assert exit_.value.code == 2 and "n_action_steps=9 > chunk_size=8" in capsys.readouterr().err


def test_resume_without_config_continues_the_runs_own_config(tmp_path, capsys):
    """`avavla train --stage ppo --out RUN --resume` trains what RUN was trained with, not the default preset."""
    run = tmp_path / "run"
    run.mkdir()
    saved = TrainConfig.preset_config("tiny").override({"data.root": "data/mine", "bc.steps": 7, "out_dir": str(run)})
    saved.save(run / "train_config.json")
    resumed = _printed(capsys, "--stage", "ppo", "--out", str(run), "--resume")
    assert resumed == json.loads((run / "train_config.json").read_text())
    assert _printed(capsys, "--out", str(run), "--resume", "--set", "bc.steps=9")["bc"]["steps"] == 9  # on top
    assert _printed(capsys, "--out", str(run))["data"]["root"] != "data/mine"  # without --resume: the preset
    other = tmp_path / "other.json"
    TrainConfig.preset_config("tiny").override({"data.root": "data/other"}).save(other)
    assert _printed(capsys, "--out", str(run), "--resume", "--config", str(other))["data"]["root"] == "data/other"
    fresh = _printed(capsys, "--out", str(tmp_path / "new"), "--resume")  # no train_config.json there: the preset
    assert fresh["data"]["root"] == TrainConfig.preset_config("small").data.root
