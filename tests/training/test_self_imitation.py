"""Stage 3 self-imitation: label chunks from executed actions, the success replay, and its update."""

import pytest
import torch

from avavla.config import AVAConfig
from avavla.policy import AVAPolicy
from avavla.training.config import PPOConfig
from avavla.training.ppo import PPOLoss, make_optimizers, self_imitation_update
from avavla.training.ppo_rollout import Rollout
from avavla.training.run import frozen
from avavla.training.self_imitation import SuccessReplay, executed_chunks
from avavla.utils.fake import fake_obs


def test_label_chunks_are_the_next_executed_actions_padded_at_the_end():
    executed = torch.arange(5.0)[:, None].repeat(1, 2)  # actions 0..4, A = 2
    labels, is_pad = executed_chunks(executed, torch.tensor([0, 2, 4]), chunk_size=3)
    assert labels[:, :, 0].tolist() == [[0, 1, 2], [2, 3, 4], [4, 4, 4]]  # the last action repeats, as in the dataset
    assert is_pad.tolist() == [[False] * 3, [False] * 3, [False, True, True]]
    with pytest.raises(ValueError, match="non-empty"):
        executed_chunks(torch.zeros(0, 2), torch.tensor([0]), 3)


def grouped_rollout(n_exec: list[list[int]], H: int = 4, A: int = 2) -> Rollout:
    """T x N control steps whose chunk entries encode (t, n, j) as 100 t + 10 n + j, so labels are checkable."""
    T, N = len(n_exec), len(n_exec[0])
    t, n, j = torch.meshgrid(torch.arange(T), torch.arange(N), torch.arange(H), indexing="ij")
    action = (100 * t + 10 * n + j).float()[..., None].expand(T, N, H, A).clone()
    zeros = torch.zeros(T, N, 2)
    return Rollout(
        obs={"observation.state": torch.arange(T * N).float().reshape(T, N, 1)},
        tasks=[f"task {i}" for i in range(N)],
        u=zeros[..., None],
        action=action,
        log_prob=zeros,
        values=zeros,
        rewards=zeros,
        dones=torch.zeros(T, N),
        n_exec=torch.tensor(n_exec).float(),
        last_value=torch.zeros(N),
        reasoning_entropy=zeros[..., :1],
    )


def test_replay_keeps_the_live_decisions_of_successful_episodes_only():
    # env 0 succeeds after chunks of 2 and 1 steps (then frozen: 0 steps), env 1 fails, env 2 succeeds after 2 + 2 + 2
    rollout = grouped_rollout([[2, 2, 2], [1, 2, 2], [0, 2, 2]])
    replay = SuccessReplay(capacity=100, chunk_size=3)
    added = replay.add(rollout, torch.tensor([True, False, True]), lambda a: a)
    assert added == 2 + 3 and len(replay) == 5 and replay.episodes == 2
    assert replay.tasks == ["task 0", "task 0", "task 2", "task 2", "task 2"]
    assert replay.data["observation.state"][:, 0].tolist() == [0, 3, 2, 5, 8]  # (t, n) = (0,0) (1,0) (0,2) ..
    # env 0 executed 0, 1 (step 0's chunk), then 100 (step 1's first action): labels from there on
    assert replay.data["action"][0, :, 0].tolist() == [0, 1, 100]
    assert replay.data["action"][1, :, 0].tolist() == [100, 100, 100] and replay.data["action_is_pad"][1].tolist() == [
        False,
        True,
        True,
    ]
    assert replay.data["action"][2, :, 0].tolist() == [20, 21, 120]  # env 2 at step 0
    batch = replay.sample(7)
    assert batch["action"].shape == (7, 3, 2) and len(batch["task"]) == 7


def test_replay_drops_the_oldest_decisions_past_its_capacity():
    replay = SuccessReplay(capacity=4, chunk_size=2)
    replay.add(grouped_rollout([[1, 1], [1, 1], [1, 1]]), torch.tensor([True, False]), lambda a: a)  # 3 decisions
    replay.add(grouped_rollout([[1, 1], [1, 1], [1, 1]]), torch.tensor([False, True]), lambda a: a)  # 3 more
    assert len(replay) == 4 and replay.tasks == ["task 0", "task 1", "task 1", "task 1"]
    assert replay.data["observation.state"][:, 0].tolist() == [4, 1, 3, 5]  # env 0's last, then env 1's three
    with pytest.raises(ValueError, match="empty"):
        SuccessReplay(4, 2).sample(1)
    with pytest.raises(ValueError, match="capacity"):
        SuccessReplay(0, 2)


def test_self_imitation_steps_move_the_policy_to_the_replayed_actions():
    torch.manual_seed(0)
    policy = AVAPolicy(AVAConfig.preset("tiny", action_head="gaussian"))
    c = policy.config
    obs = fake_obs(c, 16)
    target = torch.full((c.chunk_size, c.action_dim), 0.5)  # env units; the policy normalises it
    replay = SuccessReplay(capacity=100, chunk_size=c.chunk_size)
    replay.data = {k: torch.as_tensor(v) for k, v in obs.items() if k != "task"}
    replay.data["action"] = target.expand(16, -1, -1).clone()
    replay.data["action_is_pad"] = torch.zeros(16, c.chunk_size, dtype=torch.bool)
    replay.tasks = list(obs["task"])

    cfg = PPOConfig(
        advantage="grouped", group_size=2, reasoning_steps=2, minibatch_size=16, lr_policy=1e-3, self_imitation_steps=20
    )
    with frozen(policy.model.exit_gate):
        optimizers, params = make_optimizers(policy, cfg)
        loss_fn = PPOLoss(policy, cfg)
        policy.train()
        first = self_imitation_update(loss_fn, optimizers, params, replay, cfg)
        second = self_imitation_update(loss_fn, optimizers, params, replay, cfg)
    assert first["charts/replay_decisions"] == 16
    assert second["losses/self_imitation_loss"] < 0.5 * first["losses/self_imitation_loss"], (first, second)
    seen = []
    self_imitation_update(loss_fn, optimizers, params, replay, cfg, augment=lambda b: seen.append(b) or b)
    assert len(seen) == cfg.self_imitation_steps and len(seen[0]["task"]) == 16  # every replay batch augmented
    off = self_imitation_update(loss_fn, optimizers, params, SuccessReplay(10, c.chunk_size), cfg)
    assert "losses/self_imitation_loss" not in off  # an empty replay takes no step
    with pytest.raises(ValueError, match="grouped"):
        PPOConfig(self_imitation_steps=4)


def test_epochs_zero_is_the_self_imitation_ablation_only():
    from avavla.training.ppo import check_ppo

    policy = AVAPolicy(AVAConfig.preset("tiny", action_head="gaussian"))
    ablation = PPOConfig(advantage="grouped", group_size=2, reasoning_steps=2, epochs=0, self_imitation_steps=4)
    check_ppo(policy, ablation, ["reach-v3"], None)  # no error
    with pytest.raises(ValueError, match="epochs=0 must be >= 1 .or 0 with ppo.self_imitation_steps"):
        check_ppo(policy, PPOConfig(reasoning_steps=2, epochs=0), ["reach-v3"], None)
