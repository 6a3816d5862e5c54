"""Every bad input gets a ValueError that names the key, what was given and what is expected."""

import numpy as np
import pytest
import torch

from avavla.config import AVAConfig
from avavla.policy import AVAPolicy
from avavla.utils.fake import fake_obs

KEY = "observation.images.corner2"


@pytest.fixture(scope="module")
def policy():
    return AVAPolicy(AVAConfig.preset("tiny")).eval()


def bad(policy, **changes):
    obs = fake_obs(policy.config, 2)
    for k, v in changes.items():
        if v is None:
            obs.pop(k.replace("__", "."))
        else:
            obs[k.replace("__", ".")] = v
    return obs


@pytest.mark.parametrize("changes,match", [
    ({KEY: np.zeros((2, 64, 64, 3), np.uint8)}, r"observation.images.corner2.*\(B, 32, 32, 3\).*\(2, 64, 64, 3\)"),
    ({KEY: np.zeros((2, 32, 32, 3), np.float32)}, r"expected uint8.*dtype float32"),
    ({KEY: np.zeros((2, 3, 32, 32), np.uint8)}, r"expected uint8 \(B, 32, 32, 3\)"),
    ({KEY: None}, r"missing key 'observation.images.corner2'"),
    ({"observation.state": np.array([[0, 0, np.nan, 0]] * 2, np.float32)}, r"observation.state.*NaN or inf"),
    ({"observation.state": np.array([[0, 0, np.inf, 0]] * 2, np.float32)}, r"NaN or inf"),
    ({"observation.state": np.zeros((2, 5), np.float32)}, r"observation.state.*\(B, 4\).*\(2, 5\)"),
    ({"observation.state": np.zeros((2, 4), np.int64)}, r"observation.state.*float"),
    ({"observation.state": [[0.0] * 4] * 2}, r"numpy array or torch tensor"),
    ({"task": [1, 2]}, r"'task' must be a list of 2 instruction strings"),
    ({"task": "open the drawer"}, r"'task' must be a list"),
    ({"task": ["a"]}, r"'task' has 1 strings; the batch has 2"),
    ({"observation.state": np.zeros((3, 4), np.float32)}, r"batch 2; 'observation.state' has 3"),
])
def test_bad_observation(policy, changes, match):
    with pytest.raises(ValueError, match=match):
        policy.infer(bad(policy, **changes))


def test_unbatched_task_must_be_a_string(policy):
    obs = fake_obs(policy.config)
    obs["task"] = ["open the drawer"]
    with pytest.raises(ValueError, match="'task' must be an instruction string"):
        policy.infer(obs)


def test_bad_training_batch(policy):
    batch = fake_obs(policy.config, 2, with_action=True)
    batch["action"] = batch["action"][:, :2]
    with pytest.raises(ValueError, match=r"'action': expected float \(B, 4, 4\)"):
        policy(batch)
    with_history = AVAPolicy(AVAConfig.preset("tiny", history=("action",)))
    batch = fake_obs(with_history.config, 2, with_action=True)
    batch.pop("observation.prev_action")
    with pytest.raises(ValueError, match="missing key 'observation.prev_action'"):
        with_history(batch)


def test_config_errors_name_the_values():
    with pytest.raises(ValueError, match=r"unknown preset 'smal'; did you mean 'small'"):
        AVAConfig.preset("smal")
    with pytest.raises(ValueError, match=r"unknown config field 'fused_inferance'; did you mean 'fused_inference'"):
        AVAConfig.preset("small", fused_inferance=False)
    with pytest.raises(ValueError, match=r"n_action_steps=10 > chunk_size=8"):
        AVAConfig(n_action_steps=10, chunk_size=8)
    with pytest.raises(ValueError, match=r"unknown vision backbone 'hf-siglp'; did you mean 'hf-siglip'"):
        AVAConfig(vision_backbone="hf-siglp")
    with pytest.raises(ValueError, match=r"unknown text backbone 'bultin'; did you mean 'builtin'"):
        AVAConfig(text_backbone="bultin")
    with pytest.raises(ValueError, match=r"min_steps=5, max_steps=3"):
        AVAConfig(min_steps=5, max_steps=3)
    with pytest.raises(ValueError, match=r"unknown action_head 'l2'"):
        AVAConfig(action_head="l2")
    with pytest.raises(ValueError, match=r"unknown config field 'latnt_dim'; did you mean 'latent_dim'"):
        AVAConfig.from_dict({"latnt_dim": 3})


def test_config_json_round_trip(tmp_path):
    cfg = AVAConfig.preset("paper", device="cpu")
    cfg.save(tmp_path / "c.json")
    assert AVAConfig.load(tmp_path / "c.json") == cfg
    assert cfg.reasoning_layers == 4 and cfg.reasoning_heads == 8 and cfg.reasoning_width == 512
    assert cfg.latent_dim == 1024 and cfg.update_dim == 64 and cfg.d_model == 768 and cfg.head_layers == 4


def test_bad_stats():
    with pytest.raises(ValueError, match=r"stats lack action.min"):
        AVAPolicy(AVAConfig.preset("tiny"), stats={"observation.state": {"mean": [0] * 4, "std": [1] * 4}})
    with pytest.raises(ValueError, match=r"observation.state.mean has 3 values; expected 4"):
        AVAPolicy(AVAConfig.preset("tiny"), stats={"observation.state": {"mean": [0] * 3, "std": [1] * 4}})
    assert torch.is_tensor(AVAPolicy(AVAConfig.preset("tiny")).normalizer.has_stats)


def test_default_config_serialises():
    # regression: a field named like the `preset` classmethod took the method as its default
    cfg = AVAConfig()
    assert cfg.preset_name == "small"
    assert AVAConfig.from_dict(__import__("json").loads(__import__("json").dumps(cfg.to_dict()))) == cfg
