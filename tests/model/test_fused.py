"""The fused inference iteration (model/fused.py) against the nn.Module path it replaces."""

import pytest
import torch

from avavla.config import AVAConfig
from avavla.policy import AVAPolicy
from avavla.policy.inputs import check_observation
from avavla.utils.fake import fake_obs

B = 5


def _policy(**kw):
    torch.manual_seed(0)
    policy = AVAPolicy(AVAConfig.preset("tiny", max_steps=8, **kw)).eval()
    with torch.no_grad():  # the mean and log-std layers start at zero: give u some effect
        for p in policy.model.reasoning_policy.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return policy


def _reason(policy, obs, fused, **kw):
    policy.config.fused_inference = fused
    policy.reset()
    got = {}

    def on_exit(rows, z, actions, steps):
        got.update({int(r): a for r, a in zip(rows, actions, strict=True)})

    with torch.inference_mode():
        ctx = policy.encode(obs, carried=True)
        r = policy.model.reason(ctx, policy.tau, 1, 8, on_exit=on_exit, **kw)
    return r, torch.stack([got[i] for i in range(B)])


@pytest.mark.parametrize("head", ["l1", "gaussian", "bins"])
@pytest.mark.parametrize("dynamic", [True, False])
def test_fused_loop_equals_the_module_loop(head, dynamic):
    policy = _policy(action_head=head, reasoning_layers=2)
    obs = check_observation(fake_obs(policy.config, B, seed=1), policy.config)
    exit_at = torch.tensor([1, 8, 3, 2, 5])
    ref, a_ref = _reason(policy, obs, False, exit_at=exit_at, dynamic=dynamic)
    fus, a_fus = _reason(policy, obs, True, exit_at=exit_at, dynamic=dynamic)
    assert fus.steps.tolist() == ref.steps.tolist() == exit_at.tolist()
    assert torch.allclose(fus.z, ref.z, atol=1e-5, rtol=0)
    assert torch.allclose(fus.exit_scores.nan_to_num(-1), ref.exit_scores.nan_to_num(-1), atol=1e-5, rtol=0)
    assert torch.allclose(a_fus, a_ref, atol=1e-5, rtol=0)


def test_gate_driven_exits_match():
    policy = _policy()
    obs = check_observation(fake_obs(policy.config, B, seed=2), policy.config)
    full, _ = _reason(policy, obs, False, dynamic=False)
    policy.tau = float(full.exit_scores[:, 1:].median())  # splits the samples over depths
    ref, _ = _reason(policy, obs, False)
    fus, _ = _reason(policy, obs, True)
    assert fus.steps.tolist() == ref.steps.tolist()
    assert len(set(ref.steps.tolist())) > 1
    assert torch.allclose(fus.z, ref.z, atol=1e-5, rtol=0)


def test_predict_uses_the_fused_path_and_matches():
    policy = _policy()
    obs = fake_obs(policy.config, B, seed=4)
    outs = []
    for fused in (False, True):
        policy.config.fused_inference = fused
        policy.reset()
        outs.append(policy.predict_action_chunk(obs))
    assert torch.allclose(outs[0], outs[1], atol=1e-5, rtol=0)


def test_prepared_weights_follow_parameter_changes():
    policy = _policy()
    obs = check_observation(fake_obs(policy.config, B, seed=5), policy.config)
    exit_at = torch.full((B,), 4)
    before, _ = _reason(policy, obs, True, exit_at=exit_at)
    # an optimiser step in place (what training does between evaluations)
    opt = torch.optim.SGD(policy.model.transition.parameters(), lr=0.05)
    for p in policy.model.transition.parameters():
        p.grad = torch.randn_like(p)
    opt.step()
    stepped, _ = _reason(policy, obs, True, exit_at=exit_at)
    ref, _ = _reason(policy, obs, False, exit_at=exit_at)
    assert not torch.allclose(before.z, stepped.z, atol=1e-3)
    assert torch.allclose(stepped.z, ref.z, atol=1e-5, rtol=0)
    # load_state_dict back to other weights
    state = {k: v.clone() for k, v in _policy().model.state_dict().items()}
    policy.model.load_state_dict(state)
    loaded, _ = _reason(policy, obs, True, exit_at=exit_at)
    assert torch.allclose(loaded.z, before.z, atol=1e-6, rtol=0)
    # a dtype change
    policy.model.double()
    policy.config.fused_inference = True
    with torch.inference_mode():
        ctx = policy.model.context(
            policy.model.encoder(
                [img for img in obs["images"]],
                obs["state"].double(),
                obs["tasks"],
                torch.zeros(B, policy.config.action_dim, dtype=torch.float64),
            )
        )
        r = policy.model.reason(ctx, 2.0, 1, 4)
    assert r.z.dtype == torch.float64


def test_module_path_is_used_under_autograd():
    policy = _policy()
    obs = check_observation(fake_obs(policy.config, B, seed=6), policy.config)
    ctx = policy.encode(obs, carried=True)
    z = policy.model.reason(ctx, 2.0, 1, 3).z
    assert z.requires_grad  # the fused path has no autograd; reason() fell back to the modules


def test_dynamic_batching_leaves_the_callers_context_unchanged():
    policy = _policy()
    obs = check_observation(fake_obs(policy.config, 8, seed=7), policy.config)
    with torch.inference_mode():
        ctx = policy.encode(obs, carried=True)
        kv = ctx.kv.clone()
        exit_at = torch.tensor([1, 6, 2, 8, 1, 3, 7, 2])  # exits that move live rows forward
        first = policy.model.reason(ctx, 2.0, 1, 8, exit_at=exit_at)
        assert torch.equal(ctx.kv, kv)
        again = policy.model.reason(ctx, 2.0, 1, 8, exit_at=exit_at)  # the same context, reused
        assert torch.equal(first.z, again.z)
        donated = policy.model.reason(ctx, 2.0, 1, 8, exit_at=exit_at, donate=True)  # reorders ctx.kv in place
        assert torch.equal(donated.z, first.z)
        assert not torch.equal(ctx.kv, kv)
        with pytest.raises(ValueError, match="donated"):
            policy.model.reason(ctx, 2.0, 1, 8)
        assert policy.model.decode(donated.z, ctx).shape[0] == 8  # decoding reads only pooled o~


def test_inference_mode_tensors_are_handled():
    torch.manual_seed(0)
    with torch.inference_mode():  # parameters without version counters
        made_here = AVAPolicy(AVAConfig.preset("tiny")).eval()
        assert made_here.predict_action_chunk(fake_obs(made_here.config, 2)).shape[0] == 2
    policy = _policy()
    obs = check_observation(fake_obs(policy.config, B, seed=8), policy.config)
    exit_at = torch.tensor([1, 4, 2, 6, 3])
    with torch.inference_mode():
        ctx = policy.encode(obs, carried=True)
        ref = policy.model.reason(ctx, 2.0, 1, 8, exit_at=exit_at)
        ctx2 = policy.encode(obs, carried=True)
    with torch.no_grad():  # keys/values are inference tensors: compaction must not write into them
        got = policy.model.reason(ctx2, 2.0, 1, 8, exit_at=exit_at)
    assert torch.allclose(got.z, ref.z, atol=1e-6, rtol=0)


def test_reason_refuses_bad_depth_bounds():
    policy = _policy()
    obs = check_observation(fake_obs(policy.config, 2, seed=9), policy.config)
    with torch.inference_mode():
        ctx = policy.encode(obs, carried=True)
        with pytest.raises(ValueError, match="min_steps=1, max_steps=0"):
            policy.model.reason(ctx, 0.5, 1, 0)


def test_weights_prepared_under_autocast_serve_calls_without_it():
    """The first call under a bf16 autocast builds the fused weights; a later float call must still work and
    match the module path (weights multiplied out under autocast used to be bf16: Float and BFloat16 error)."""
    policy = _policy()
    obs = check_observation(fake_obs(policy.config, B, seed=7), policy.config)
    exit_at = torch.tensor([1, 8, 3, 2, 5])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        _, a_bf16 = _reason(policy, obs, True, exit_at=exit_at)
    fus, a_fus = _reason(policy, obs, True, exit_at=exit_at)
    ref, a_ref = _reason(policy, obs, False, exit_at=exit_at)
    assert a_fus.dtype == torch.float32
    assert torch.allclose(a_fus, a_ref, atol=1e-5, rtol=0)
    assert torch.allclose(fus.z, ref.z, atol=1e-5, rtol=0)
    assert not torch.equal(a_bf16.float(), a_ref)  # the autocast call did run in bf16
    assert torch.allclose(a_bf16.float(), a_ref, atol=0.05, rtol=0)
