"""Shapes of every module, gradients by stage, the action-head forms."""

import math

import pytest
import torch

from avavla.config import AVAConfig
from avavla.policy import AVAPolicy
from avavla.policy.inputs import check_observation
from avavla.utils.fake import fake_obs

B = 3


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return AVAPolicy(AVAConfig.preset("tiny"))


def context(policy, batch_size=B):
    obs = check_observation(fake_obs(policy.config, batch_size, with_action=True), policy.config)
    obs["observation.prev_action"] = torch.zeros(batch_size, policy.config.action_dim)
    return policy.encode(obs, carried=False)


def test_module_shapes(tiny):
    cfg, m = tiny.config, tiny.model
    ctx = context(tiny)
    assert ctx.obs.tokens.shape == (B, cfg.n_tokens, cfg.d_model)
    assert ctx.obs.valid.shape == (B, cfg.n_tokens) and ctx.obs.pooled.shape == (B, cfg.d_model)
    z = m.init_latent(ctx)
    assert z.shape == (B, cfg.latent_dim)
    mean, log_std = m.reasoning_policy(z, ctx.policy_kv, ctx.bias)
    assert mean.shape == log_std.shape == (B, cfg.update_dim)
    assert torch.all(mean == 0), "pi_phi must start as zero-mean noise (paper appendix, Stage 1)"
    dz = m.transition(z, mean, ctx.transition_kv, ctx.bias)
    assert dz.shape == (B, cfg.latent_dim)
    e = m.exit_gate(z)
    assert e.shape == (B,) and torch.all((e > 0) & (e < 1))
    assert m.act(z, ctx).mean.shape == (B, cfg.chunk_size, cfg.action_dim)
    assert m.critic(z, ctx.obs.pooled).shape == (B,)


def test_text_padding_is_masked(tiny):
    ctx = context(tiny)
    # "open the drawer" has 4 tokens with CLS, so the rest of the text slots must be masked
    n_vision = tiny.config.vision_tokens_side**2
    text_valid = ctx.obs.valid[0, n_vision : n_vision + tiny.config.max_text_tokens]
    assert text_valid.sum().item() == 4
    assert torch.isinf(ctx.bias[0, 0, 0, n_vision + 4])


def test_eval_mode_caches_instruction_tokens_only_without_autograd():
    policy = AVAPolicy(AVAConfig.preset("tiny")).eval()
    cache = policy.model.encoder._text_cache
    for _ in range(2):  # eval mode with gradients (a gradient of the evaluated policy): every pass its own graph
        context(policy).obs.pooled.sum().backward()
    assert not cache
    with torch.inference_mode():
        context(policy)
    assert len(cache) == len(set(fake_obs(policy.config, B)["task"])) > 0  # one entry per distinct instruction


def _grad_owners(policy, **forward_kw):
    policy.zero_grad(set_to_none=True)
    batch = fake_obs(policy.config, B, with_action=True)
    loss, logs = policy(batch, **forward_kw)
    loss.backward()
    got = {n.split(".")[1] for n, p in policy.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    return got, logs


def test_bc_gradients_reach_encoder_transition_head_only(tiny):
    got, logs = _grad_owners(tiny, u_mode="zero")
    assert {"encoder", "init", "transition", "action_head"} <= got
    assert not got & {"reasoning_policy", "exit_gate", "critic"}
    assert math.isfinite(logs["loss"]) and logs["loss"] == pytest.approx(logs["action_loss"])


def test_warmup_gradients_reach_reasoning_policy(tiny):
    got, logs = _grad_owners(tiny, u_mode="sample", smoothness_weight=0.1)
    assert "reasoning_policy" in got and "transition" in got
    assert logs["loss"] == pytest.approx(logs["action_loss"] + 0.1 * logs["smoothness"], rel=1e-5)


def test_every_parameter_of_the_encoder_trains_in_bc(tiny):
    tiny.zero_grad(set_to_none=True)
    loss, _ = tiny(fake_obs(tiny.config, B, with_action=True), u_mode="zero")
    loss.backward()
    dead = [n for n, p in tiny.model.encoder.named_parameters() if p.grad is None]
    assert dead == []


@pytest.mark.parametrize("kind", ["l1", "gaussian", "bins"])
def test_action_head_forms(kind):
    torch.manual_seed(0)
    cfg = AVAConfig.preset("tiny", action_head=kind, n_bins=11)
    policy = AVAPolicy(cfg)
    ctx = context(policy)
    out = policy.model.act(policy.model.init_latent(ctx), ctx)
    assert out.mean.shape == (B, cfg.chunk_size, cfg.action_dim)
    target = torch.rand(B, cfg.chunk_size, cfg.action_dim) * 2 - 1
    pad = torch.zeros(B, cfg.chunk_size, dtype=torch.bool)
    pad[:, -1] = True
    loss = policy.model.action_head.loss(out, target, pad)
    assert loss.shape == (B,) and torch.isfinite(loss).all()
    # padded steps do not count: changing the target there leaves the loss unchanged
    target2 = target.clone()
    target2[:, -1] = -target2[:, -1]
    assert torch.allclose(loss, policy.model.action_head.loss(out, target2, pad))
    if kind == "l1":
        with pytest.raises(ValueError, match="deterministic"):
            policy.model.action_head.sample(out)
        return
    a = policy.model.action_head.sample(out, generator=torch.Generator().manual_seed(0))
    lp = policy.model.action_head.log_prob(out, a)
    assert lp.shape == (B,) and torch.isfinite(lp).all()
    if kind == "gaussian":
        ref = torch.distributions.Normal(out.mean, out.log_std.exp().expand_as(out.mean))
        assert torch.allclose(lp, ref.log_prob(a).flatten(1).sum(-1), atol=1e-4)
        assert torch.allclose(policy.model.action_head.entropy(out), ref.entropy().flatten(1).sum(-1), atol=1e-4)


def test_reasoning_policy_log_prob_matches_torch_normal(tiny):
    ctx = context(tiny)
    z = tiny.model.init_latent(ctx)
    step = tiny.model.step(z, ctx, u_mode="sample", generator=torch.Generator().manual_seed(1))
    ref = torch.distributions.Normal(step.u_mean, step.u_log_std.exp())
    assert torch.allclose(step.log_prob, ref.log_prob(step.u).sum(-1), atol=1e-4)
    assert torch.allclose(step.entropy, ref.entropy().sum(-1), atol=1e-4)
