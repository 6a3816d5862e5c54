import json

import pytest

from avavla.cli import main
from avavla.evaluation import task_metrics

pytestmark = pytest.mark.sim


def test_eval_cli_smoke(tmp_path, capsys):
    rc = main(
        [
            "eval",
            "--policy",
            "random",
            "--suite",
            "reach",
            "--episodes-per-task",
            "2",
            "--max-steps",
            "10",
            "--image-size",
            "32",
            "--sync",
            "--no-progress",
            "--perturb",
            "lighting=1",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    info = json.loads((tmp_path / "eval_info.json").read_text())
    assert task_metrics(info)["reach-v3"]["n_episodes"] == 2
    assert info["config"]["env"]["perturbations"]
    assert "reproduce: avavla eval" in capsys.readouterr().err


def test_env_follows_checkpoint_unless_flags_say_otherwise():
    from types import SimpleNamespace

    from avavla.evaluation.cli import build_parser, env_overrides, load_policy

    policy = SimpleNamespace(config=SimpleNamespace(image_size=96, cameras=["gripperPOV"]))
    args = build_parser().parse_args(["--policy", "x", "--out", "y"])
    assert env_overrides(policy, args) == {"image_size": 96, "cameras": ("gripperPOV",)}
    args = build_parser().parse_args(
        ["--policy", "x", "--out", "y", "--image-size", "32", "--cameras", "corner,corner2"]
    )
    assert env_overrides(policy, args) == {"image_size": 32, "cameras": ("corner", "corner2")}
    assert env_overrides(object(), build_parser().parse_args(["--policy", "x", "--out", "y"])) == {
        "image_size": 64,
        "cameras": ("corner2",),
    }
    assert type(load_policy("expert")).__name__ == "ExpertPolicy"


def test_eval_cli_bad_policy_is_one_line_error(tmp_path):
    from avavla.evaluation.cli import cli_main

    with pytest.raises(SystemExit) as exc:
        cli_main(["--policy", str(tmp_path / "missing"), "--out", str(tmp_path / "out")])
    assert str(exc.value).startswith("avavla eval: ") and "config.json" in str(exc.value)


def test_agreement_flag_switches_a_checkpoint_to_deer_vla_exits():
    import torch

    from avavla.config import AVAConfig
    from avavla.evaluation.cli import build_parser, set_budgets
    from avavla.policy import AVAPolicy
    from avavla.policy.inputs import check_observation
    from avavla.utils.fake import fake_obs

    def parse(*flags):
        return build_parser().parse_args(["--policy", "x", "--out", "y", *flags])

    torch.manual_seed(0)
    policy = AVAPolicy(AVAConfig.preset("tiny")).eval()  # a gate checkpoint
    reference = AVAPolicy(AVAConfig.preset("tiny", exit_rule="agreement", agreement_eta=10.0)).eval()
    reference.load_state_dict(policy.state_dict())
    set_budgets(policy, parse("--agreement", "10"))
    assert policy.config.exit_rule == "agreement" and policy.config.agreement_eta == 10.0
    obs = check_observation(fake_obs(policy.config, 4), policy.config)
    steps = policy.reason(obs)[1].steps
    assert steps.tolist() == reference.reason(obs)[1].steps.tolist() == [2] * 4  # eta 10: depth 2 agrees
    for flags, message in (
        (("--agreement", "0.1", "--tau", "0.5"), "takes no --tau"),
        (("--agreement", "-1"), "must be >= 0"),
    ):
        with pytest.raises(SystemExit, match=message):
            set_budgets(AVAPolicy(AVAConfig.preset("tiny")), parse(*flags))
