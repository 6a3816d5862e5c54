"""Per-depth exit adapters: identity at first, never at full depth, and the same through every loop."""

import pytest
import torch

from avavla.config import AVAConfig
from avavla.policy import AVAPolicy
from avavla.policy.inputs import check_observation
from avavla.utils.fake import fake_obs

B, K = 6, 5


def adapted_policy(scale: float = 0.5) -> AVAPolicy:
    """A tiny policy with an adapter whose output layer is random (so it changes early exits)."""
    torch.manual_seed(0)
    policy = AVAPolicy(AVAConfig.preset("tiny", max_steps=K, train_steps=K)).eval()
    policy.add_exit_adapter(8, seed=1)
    with torch.no_grad():
        for p in (policy.model.exit_adapter.w2, policy.model.exit_adapter.b2):
            p.copy_(scale * torch.randn(p.shape, generator=torch.Generator().manual_seed(2)))
    return policy


def by_hand(policy, obs, exit_at):
    """Each sample's executed chunk when it exits at exit_at[i], from the modules: unroll, adapt, decode."""
    model = policy.model
    with torch.no_grad():
        ctx = policy.encode(obs, carried=False)
        _, steps = model.unroll(ctx, K, u_mode="mean")
        per_depth = [model.act(model.exit_latent(s.z, d + 1), ctx).mean for d, s in enumerate(steps)]
    return torch.stack([per_depth[int(d) - 1][i] for i, d in enumerate(exit_at)])


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("dynamic", [True, False])
def test_early_exits_decode_the_adapted_latent_and_full_depth_ignores_it(fused, dynamic):
    policy = adapted_policy()
    policy.model.cfg.fused_inference = fused
    obs = check_observation(fake_obs(policy.config, B, seed=3), policy.config)
    exit_at = torch.tensor([1, 3, K, 2, K, 4])
    seen = {}

    def on_exit(rows, z, actions, steps):
        for row, a in zip(rows.tolist(), actions):
            seen[row] = a

    with torch.inference_mode():
        ctx = policy.encode(obs, carried=False)
        r = policy.model.reason(ctx, 0.5, 1, K, dynamic=dynamic, exit_at=exit_at, on_exit=on_exit)
        decoded = policy.model.decode(r.z, ctx)
    expected = by_hand(policy, obs, exit_at)
    assert r.steps.tolist() == exit_at.tolist()
    assert torch.allclose(decoded, expected, atol=1e-5)
    assert torch.allclose(torch.stack([seen[i] for i in range(B)]), expected, atol=1e-5)
    # the adapter changes what the early exits execute, not the full depth's action
    policy.model.exit_adapter = None
    plain = by_hand(policy, obs, exit_at)
    early = exit_at < K
    assert (decoded[early] - plain[early]).abs().amax() > 1e-2
    assert torch.equal(expected[~early], plain[~early])


def test_an_untrained_adapter_is_the_identity_and_exit_scores_ignore_it():
    policy = adapted_policy(scale=0.0)
    obs = check_observation(fake_obs(policy.config, B, seed=4), policy.config)
    exit_at = torch.tensor([1, 2, 3, 4, 5, 1])
    with torch.inference_mode():
        ctx = policy.encode(obs, carried=False)
        with_adapter = policy.model.reason(ctx, 0.5, 1, K, exit_at=exit_at)
        a = policy.model.decode(with_adapter.z, ctx)
        policy.model.exit_adapter = None
        ctx = policy.encode(obs, carried=False)
        without = policy.model.reason(ctx, 0.5, 1, K, exit_at=exit_at)
        b = policy.model.decode(without.z, ctx)
    assert torch.equal(a, b)
    assert torch.equal(with_adapter.exit_scores.nan_to_num(-1), without.exit_scores.nan_to_num(-1))


def test_the_agreement_rule_compares_the_actions_exits_would_execute():
    policy = adapted_policy()
    policy.set_exit_rule("agreement", agreement_eta=0.3)
    obs = check_observation(fake_obs(policy.config, B, seed=5), policy.config)
    n_exec = policy.config.n_action_steps
    with torch.inference_mode():
        ctx = policy.encode(obs, carried=False)
        r = policy.model.reason(ctx, 0.5, 1, K)
    with torch.no_grad():
        ctx = policy.encode(obs, carried=False)
        _, steps = policy.model.unroll(ctx, K, u_mode="mean")
        model = policy.model
        acts = [model.act(model.exit_latent(s.z, d + 1), ctx).mean[:, :n_exec] for d, s in enumerate(steps)]
    for i in range(B):
        agree = [k for k in range(1, K) if (acts[k][i] - acts[k - 1][i]).abs().max() <= 0.3]
        assert r.steps[i].item() == (agree[0] + 1 if agree else K)


def test_saved_adapters_load_and_bad_depths_or_widths_are_refused(tmp_path):
    policy = adapted_policy()
    policy.save_pretrained(tmp_path / "p")
    loaded = AVAPolicy.from_pretrained(tmp_path / "p")
    assert loaded.config.exit_adapter_hidden == 8
    assert torch.equal(loaded.model.exit_adapter.w2, policy.model.exit_adapter.w2)
    z = torch.randn(3, policy.config.latent_dim)
    assert torch.equal(policy.model.exit_latent(z, K), z) and torch.equal(policy.model.exit_latent(z, K + 3), z)
    assert not torch.equal(policy.model.exit_latent(z, 1), z)
    with pytest.raises(ValueError, match="at least one iteration"):
        policy.model.exit_latent(z, 0)
    with pytest.raises(ValueError, match="already has an exit adapter of hidden width 8"):
        policy.add_exit_adapter(16)
    with pytest.raises(ValueError, match="exit_adapter_hidden=-1 must be >= 0"):
        AVAConfig.preset("tiny", exit_adapter_hidden=-1)
