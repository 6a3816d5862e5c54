"""Fail early (issue 13): every stage's preconditions before the first step, and the run's stored split."""

import json

import pytest

from avavla.data import make_synthetic_dataset
from avavla.training.cli import cli_main
from avavla.training.config import STAGES, TrainConfig
from avavla.training.pipeline import train
from avavla.training.preflight import SPLIT_JSON


def _cfg(root, out, **sets) -> TrainConfig:
    base = {"data.root": str(root), "out_dir": str(out), "model.image_size": 32, "model.cnn_channels": [8, 16]}
    return TrainConfig.preset_config("tiny").override({**base, **sets})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_synthetic_dataset(tmp_path_factory.mktemp("data") / "ds", episodes_per_task=4, image_size=32)


@pytest.fixture
def no_package(monkeypatch):
    """Make `names` look uninstalled to require_extra."""
    from avavla.utils import extras

    def hide(*names):
        real = extras.find_spec
        monkeypatch.setattr(extras, "find_spec", lambda m: None if m in names else real(m))

    return hide


def test_stage_all_without_held_out_episodes_fails_before_the_first_step(tmp_path):
    root = make_synthetic_dataset(tmp_path / "ds", episodes_per_task=1, image_size=32)  # one episode per task
    with pytest.raises(ValueError, match="stage 'calibrate' needs held-out episodes"):
        train(_cfg(root, tmp_path / "run"), list(STAGES), show_progress=False)
    assert not (tmp_path / "run").exists()  # nothing trained, nothing written


def test_ppo_without_the_sim_extra_fails_before_the_first_step(dataset, tmp_path, no_package):
    no_package("metaworld")
    with pytest.raises(ValueError, match=r"stage 'ppo' .* needs the 'sim' extra .*pip install 'avavla\[sim\]'"):
        train(_cfg(dataset, tmp_path / "run"), list(STAGES), show_progress=False)
    assert not (tmp_path / "run").exists()


def test_data_that_does_not_fit_the_model_fails_before_the_first_step(dataset, tmp_path):
    with pytest.raises(ValueError, match="observation.images.topview"):
        train(_cfg(dataset, tmp_path / "run", **{"model.cameras": ["corner2", "topview"]}), ["bc"], show_progress=False)
    with pytest.raises(ValueError, match="no meta/info.json"):
        train(_cfg(tmp_path / "none", tmp_path / "run"), ["bc"], show_progress=False)


def test_the_split_is_stored_and_kept_when_val_fraction_changes(dataset, tmp_path):
    out = tmp_path / "run"
    train(_cfg(dataset, out, **{"data.val_fraction": 0.25, "bc.steps": 2}), ["bc"], show_progress=False)
    split = json.loads((out / SPLIT_JSON).read_text())
    assert len(split["val"]) == 3 and len(split["train"]) == 9 and split["val_fraction"] == 0.25  # 1 of 4 per task
    assert not set(split["val"]) & set(split["train"])
    with pytest.warns(UserWarning, match="val_fraction=0.25 \\(now 0.5\\); keeping it"):
        train(
            _cfg(dataset, out, **{"data.val_fraction": 0.5, "warmup.steps": 2}),
            ["warmup"],
            resume=True,
            show_progress=False,
        )
    assert json.loads((out / SPLIT_JSON).read_text()) == split


def test_missing_mirror_packages_name_their_extra(dataset, tmp_path, no_package, capsys):
    no_package("tensorboard", "wandb")
    argv = ["--preset", "tiny", "--stage", "bc", "--out", str(tmp_path / "run"), "--set", f"data.root={dataset}"]
    with pytest.raises(
        SystemExit,
        match=r"^avavla train: --tensorboard needs the 'tensorboard' extra .*"
        r"pip install 'avavla\[tensorboard\]'$",
    ):
        cli_main([*argv, "--tensorboard"])
    with pytest.raises(SystemExit, match=r"--wandb needs the 'wandb' extra .*pip install 'avavla\[wandb\]'$"):
        cli_main([*argv, "--wandb", "proj"])
    assert not (tmp_path / "run").exists()


def test_calibrating_on_rollouts_needs_the_simulator_not_held_out_episodes(tmp_path, no_package):
    from avavla.policy import AVAPolicy
    from avavla.training.preflight import check_preconditions

    root = make_synthetic_dataset(tmp_path / "ds", episodes_per_task=1, image_size=32)  # nothing to hold out
    out = tmp_path / "run"
    cfg = _cfg(root, out, **{"calibrate.frames": "rollouts", "suite": "reach-v3"})
    AVAPolicy(cfg.model).save_pretrained(out / "ppo" / "policy")  # Stage 4 starts from a Stage 3 checkpoint
    assert check_preconditions(cfg, ["calibrate"]) is None  # no stage left reads the demonstrations
    with pytest.raises(ValueError, match="stage 'calibrate' needs held-out episodes"):
        check_preconditions(_cfg(root, out), ["calibrate"])  # demo frames: the held-out episodes are needed
    no_package("metaworld")
    with pytest.raises(ValueError, match=r"stage 'calibrate' .* needs the 'sim' extra"):
        check_preconditions(cfg, ["calibrate"])
