"""Where things are survives the encoder (issue 8): permuting the vision tokens changes what the
policy reads, unless the config asks for the order-invariant legacy read-out."""

import json

import pytest
import torch

from avavla.config import LEGACY_DEFAULTS, AVAConfig
from avavla.policy import AVAPolicy
from avavla.policy.inputs import check_observation
from avavla.utils.fake import fake_obs


def _encode(policy, obs, permute: bool):
    """Encoder output with the vision backbone's tokens in grid order or reversed."""
    vision = policy.model.encoder.vision
    original = vision.forward

    def permuted(images):
        tokens = original(images)
        return tokens.flip(1) if permute else tokens

    vision.forward = permuted
    try:
        with torch.no_grad():
            ctx = policy.encode(check_observation(obs, policy.config), carried=False)
            _, steps = policy.model.unroll(ctx, 2, "mean")  # the attention reads of o~ count too
            return ctx.obs.pooled, policy.model.act(steps[-1].z, ctx).mean
    finally:
        vision.forward = original


@pytest.mark.parametrize(
    "vision_pos,readout,invariant",
    [
        ("none", "mean", True),  # the legacy read-out: a permutation of the image's tokens is invisible
        ("learned", "mean", False),
        ("none", "flatten", False),
        ("learned", "flatten", False),
        ("learned", "flatten-8", False),  # each token projected to 8 wide before flattening
    ],
)
def test_token_order_reaches_the_action(vision_pos, readout, invariant):
    torch.manual_seed(0)
    readout, _, width = readout.partition("-")
    cfg = AVAConfig.preset("tiny", vision_pos=vision_pos, readout=readout, readout_token_dim=int(width or 0))
    policy = AVAPolicy(cfg).eval()
    with torch.no_grad():  # a trained size: at init (std 0.02) attention is near uniform and moves little
        policy.model.encoder.camera_embed.normal_(std=1.0)
    obs = fake_obs(policy.config, 2)
    pooled, action = _encode(policy, obs, permute=False)
    pooled_p, action_p = _encode(policy, obs, permute=True)
    moved = (action - action_p).abs().max().item()
    if invariant:
        assert moved < 1e-6 and torch.allclose(pooled, pooled_p, atol=1e-6)
    else:
        assert moved > 1e-5, f"permuting vision tokens moved the action by only {moved:.2e}"


def test_flatten_readout_sees_every_camera_and_the_state():
    torch.manual_seed(0)
    cfg = AVAConfig.preset("tiny", cameras=("corner2", "behindGripper"))
    policy = AVAPolicy(cfg).eval()
    obs = fake_obs(cfg, 2)
    base = _encode(policy, obs, permute=False)[0]
    for key in ("observation.images.behindGripper", "observation.state"):
        changed = dict(obs)
        changed[key] = obs[key][::-1].copy()  # swap the two samples' values of this input only
        assert (_encode(policy, changed, permute=False)[0] - base).abs().max() > 1e-4, key


def test_projected_readout_has_the_parameters_it_states():
    full = AVAPolicy(AVAConfig.preset("tiny", cameras=("corner2", "behindGripper"))).model.encoder
    small = AVAPolicy(AVAConfig.preset("tiny", cameras=("corner2", "behindGripper"), readout_token_dim=4)).model.encoder
    D, r = full.cfg.d_model, 4
    n_in = full.readout[0].in_features // D  # 2 cameras x tokens, the state, the text's mean (no history in tiny)
    assert n_in == 2 * full.cfg.vision_tokens_side**2 + 2
    count = sum(p.numel() for m in (small.readout_token, small.readout) for p in m.parameters())
    assert count == (D * r + r) + (n_in * r * D + D) + 2 * D  # token map, flattened map, LayerNorm
    assert full.readout_token is None and count < sum(p.numel() for p in full.readout.parameters()) / 4


@pytest.mark.parametrize(
    "fields,match",
    [(dict(readout_token_dim=-1), "must be >= 0"), (dict(readout="mean", readout_token_dim=8), "readout='flatten'")],
)
def test_bad_readout_widths_say_what_is_expected(fields, match):
    with pytest.raises(ValueError, match=match):
        AVAConfig.preset("tiny", **fields)


def test_old_checkpoints_load_with_the_read_out_they_were_trained_with(tmp_path):
    legacy = AVAPolicy(AVAConfig.preset("tiny", **LEGACY_DEFAULTS, history=("action",)))
    legacy.save_pretrained(tmp_path / "old")
    saved = json.loads((tmp_path / "old" / "config.json").read_text())
    for field in LEGACY_DEFAULTS:  # a config.json written before these fields existed
        saved.pop(field)
    (tmp_path / "old" / "config.json").write_text(json.dumps(saved))
    loaded = AVAPolicy.from_pretrained(tmp_path / "old")
    assert loaded.config.vision_pos == "none" and loaded.config.readout == "mean"
    obs = fake_obs(loaded.config, 2)
    assert torch.equal(legacy.eval().predict_action_chunk(obs), loaded.eval().predict_action_chunk(obs))


def test_bad_readout_names_suggest_the_nearest():
    with pytest.raises(ValueError, match="flatten"):
        AVAConfig(readout="flaten")
    with pytest.raises(ValueError, match="learned"):
        AVAConfig(vision_pos="learn")


def test_spatial_softmax_returns_the_position_of_a_dot():
    from avavla.model.backbones import SpatialSoftmax

    kp = SpatialSoftmax(1, 1)
    with torch.no_grad():
        kp.score.weight.fill_(40.0)
        kp.score.bias.zero_()
    x = torch.zeros(2, 1, 16, 16)
    x[0, 0, 3, 12] = 1.0  # row 3, column 12
    x[1, 0, 15, 0] = 1.0  # bottom-left corner
    step = 2 / 15
    expected = torch.tensor([[[-1 + 12 * step, -1 + 3 * step]], [[-1.0, 1.0]]])  # (x, y) in [-1, 1]
    assert torch.allclose(kp(x), expected, atol=1e-3)


def test_keypoints_carry_a_sub_token_shift_to_the_tokens():
    """A 1-px dot moved by 2 px stays inside one 16-px token cell; the keypoint read-out still sees it."""
    torch.manual_seed(0)
    cfg = AVAConfig.preset("tiny", keypoints=8, cnn_channels=(8, 16, 16))
    policy = AVAPolicy(cfg).eval()
    backbone = policy.model.encoder.vision
    with torch.no_grad():
        backbone.keypoints.log_temperature.fill_(-3.0)  # sharp maps, as training makes them
    images = torch.zeros(2, cfg.image_size, cfg.image_size, 3, dtype=torch.uint8)
    images[0, 20, 20] = 255
    images[1, 20, 22] = 255
    with torch.no_grad():
        points = backbone.keypoints(backbone.convs[:6](images.permute(0, 3, 1, 2).float() / 255 - 0.5))
        tokens = backbone(images)
    assert (points[0] - points[1]).abs().max() > 1e-3
    assert (tokens[0] - tokens[1]).abs().max() > 1e-4


def test_keypoints_need_the_builtin_cnn():
    with pytest.raises(ValueError, match="keypoints=4 needs the built-in CNN"):
        AVAConfig(keypoints=4, vision_backbone="hf-siglip", vision_path="/models/x")
    assert AVAConfig.preset("tiny").keypoints == 0
