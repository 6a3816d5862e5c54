"""Self-imitation in Stage 3: behaviour cloning on the policy's own successful rollouts.

Grouped PPO trains only on groups whose episodes differ, ~20-40% of them at 70-90% success, and
then from a single bit per episode. Self-imitation learning (Oh et al. 2018) adds a supervised
term on past episodes that did better than expected; in the success-filtered form here (as in
RoboCat's self-improvement loop) every successful rollout episode becomes a demonstration: each
decision's observation, labelled with the chunk of actions the env then executed (the sampled
ones, clipped as executed, so imitation moves the mean toward the noise that succeeded). Its
loss is the BC loss, on the states the policy itself visits.

The replay lives in memory: a resumed Stage 3 starts it empty and refills it from new rollouts.
"""

from __future__ import annotations

import torch

from avavla.training.ppo_rollout import Rollout


def executed_chunks(executed: torch.Tensor, starts: torch.Tensor, chunk_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Label chunks for one episode's decisions, as the dataset builds them from demonstrations.

    executed: (L, A) the actions the env ran, in order; starts: (D,) env step at which each decision
    began. Returns ((D, H, A) executed[s : s + H], padded past the episode's end by repeating its last
    action, and the (D, H) pad mask).
    """
    if executed.ndim != 2 or not len(executed):
        raise ValueError(f"executed: expected a non-empty (L, A) sequence, got shape {tuple(executed.shape)}")
    index = starts.long()[:, None] + torch.arange(chunk_size)[None]  # (D, H)
    is_pad = index >= len(executed)
    return executed[index.clamp(max=len(executed) - 1)], is_pad


class SuccessReplay:
    """FIFO of up to `capacity` decisions from successful episodes: observation, label chunk, pad mask."""

    def __init__(self, capacity: int, chunk_size: int):
        if capacity < 1:
            raise ValueError(f"capacity={capacity}: expected >= 1 decisions")
        self.capacity, self.chunk_size = capacity, chunk_size
        self.data: dict[str, torch.Tensor] = {}  # observation keys, "action" (D, H, A), "action_is_pad" (D, H)
        self.tasks: list[str] = []
        self.episodes = 0  # successful episodes added so far

    def __len__(self) -> int:
        return len(self.tasks)

    def add(self, rollout: Rollout, success: torch.Tensor, to_env_units) -> int:
        """Every live decision of each env whose episode succeeded (grouped rollouts: one episode per env
        column). to_env_units maps the stored normalised chunks to what the env executed. Returns the
        number of decisions added."""
        blocks: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = []
        for i in torch.nonzero(success.cpu()).flatten().tolist():
            n_exec = rollout.n_exec[:, i].long().cpu()
            steps = torch.nonzero(n_exec > 0).flatten()
            if not len(steps):
                continue
            chunks = to_env_units(rollout.action[steps, i]).float().cpu()  # (D, H, A)
            executed = torch.cat([chunks[j, : n_exec[t]] for j, t in enumerate(steps.tolist())])
            starts = torch.cumsum(n_exec[steps], 0) - n_exec[steps]
            labels, is_pad = executed_chunks(executed, starts, self.chunk_size)
            blocks.append((steps, torch.full((len(steps),), i), labels, is_pad))
            self.episodes += 1
        if not blocks:
            return 0
        t_idx = torch.cat([b[0] for b in blocks])
        n_idx = torch.cat([b[1] for b in blocks])
        new = {k: v[t_idx, n_idx].cpu() for k, v in rollout.obs.items()}
        new["action"], new["action_is_pad"] = torch.cat([b[2] for b in blocks]), torch.cat([b[3] for b in blocks])
        drop = max(0, len(self.tasks) + len(t_idx) - self.capacity)  # oldest first
        self.data = {k: torch.cat([self.data[k], v])[drop:] if self.data else v[drop:] for k, v in new.items()}
        self.tasks = (self.tasks + [rollout.tasks[i] for i in n_idx.tolist()])[drop:]
        return len(t_idx)

    def sample(self, batch_size: int) -> dict:
        """A training batch in the dataset's format (raw actions; the policy normalises them)."""
        if not len(self):
            raise ValueError("the success replay is empty: no rollout episode has succeeded yet")
        idx = torch.randint(len(self), (batch_size,))
        batch = {k: v[idx] for k, v in self.data.items()}
        batch["task"] = [self.tasks[i] for i in idx.tolist()]
        return batch
