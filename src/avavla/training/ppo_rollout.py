"""Stage 3 rollouts: the decision sequence of a control step, the rollout buffer, the env loop.

One control step is K + 1 decisions (docs/architecture.md, section 2): K reasoning updates u_k ~ pi_phi(. | z_k)
with z_{k+1} = z_k + f_theta(z_k, u_k), then one action chunk a ~ pi_psi(. | z_K) whose first
n_action_steps actions are executed. Every latent state z_0..z_K has a critic value V(z_k).
Rewards (paper sec. "RL-based Latent Reasoning Denoising"): iteration k earns
-lambda1 * H(pi_phi(. | z_k)) - lambda2 * ||z_{k+1} - z_k||^2, the action decision the task reward.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

from avavla.envs import EVAL_SEED_OFFSET
from avavla.model.ava import AVAModel, ReasoningContext
from avavla.model.reasoning_policy import gaussian_entropy, gaussian_log_prob
from avavla.policy import AVAPolicy
from avavla.policy.inputs import check_observation, image_key
from avavla.training.config import PPOConfig
from avavla.training.gae import gae

PREV_ACTION, PREV_LATENT = "observation.prev_action", "observation.prev_latent"


# ---------------------------------------------------------------------------- one control step
@dataclass
class Decisions:
    """The K + 1 decisions of one control step for a batch, in sequence order."""

    u: torch.Tensor  # (B, K, U) reasoning updates
    action: torch.Tensor  # (B, H, A) normalised action chunk
    u_log_prob: torch.Tensor  # (B, K) log pi_phi(u_k | z_k)
    action_log_prob: torch.Tensor  # (B, E) log pi_psi of each of the first E actions (0 for mean actions)
    u_log_std: torch.Tensor  # (B, K, U) log sigma of pi_phi
    values: torch.Tensor  # (B, K+1) V(z_0) .. V(z_K)
    reasoning_entropy: torch.Tensor  # (B, K) H(pi_phi(. | z_k))
    smoothness: torch.Tensor  # (B, K) ||z_{k+1} - z_k||^2 / Dz (mean over latent units, as in Stage 2)
    z_final: torch.Tensor  # (B, Dz) z_K (the next step's h_{t-1} when history has "latent")

    def log_prob(self, n_exec: torch.Tensor | None = None) -> torch.Tensor:
        """(B, K+1): log pi_phi(u_k) for k < K, then log pi_psi of the actions the env executed
        (the first n_exec (B,) of the chunk; all E when None): an episode that ends mid-chunk never
        ran the rest, so its log-probability must not score them (issue 9)."""
        steps = self.action_log_prob  # (B, E)
        if n_exec is not None:
            live = torch.arange(steps.shape[1], device=steps.device)[None] < n_exec.to(steps.device)[:, None]
            steps = steps * live
        return torch.cat([self.u_log_prob, steps.sum(1, keepdim=True)], 1)


def unroll_decisions(
    model: AVAModel,
    ctx: ReasoningContext,
    n_steps: int,
    n_exec: int,
    u: torch.Tensor | None = None,
    action: torch.Tensor | None = None,
    action_mode: str = "sample",
    reasoning_mode: str = "sample",
) -> Decisions:
    """Sample a control step's decisions (u, action None) or re-evaluate stored ones under new weights.

    action_mode "mean" takes the head's mean chunk, the action evaluation executes: exploration
    is then in u alone, and the action decision is deterministic (log-probability 0).
    reasoning_mode "mean" runs every u_k at pi_phi's mean, as evaluation does (u is ignored: the
    means are recomputed under the current weights): the reasoning is then a deterministic part
    of the action policy, trained through the action's log-probability, and its decisions have
    log-probability, entropy and log sigma 0."""
    z = model.init_latent(ctx)
    latents, steps = [z], []
    for k in range(n_steps):
        if reasoning_mode == "mean":
            out = model.step(z, ctx, u_mode="mean")
            steps.append(dataclasses.replace(out, u_log_std=torch.zeros_like(out.u_mean)))
        else:
            steps.append(model.step(z, ctx, u_mode="sample", u=None if u is None else u[:, k]))
        z = steps[-1].z
        latents.append(z)
    head = model.action_head
    out = model.act(z, ctx, n_steps)  # at full depth z itself; through the exit adapter if n_steps < max_steps
    if action is None:
        action = out.mean if action_mode == "mean" else head.sample(out)
    pooled = ctx.obs.pooled.detach()
    # The critic reads detached inputs: its loss trains the critic alone (lr_critic), never the
    # encoder or the latent path, which the policy optimiser owns (lr_policy).
    values = torch.stack([model.critic(zk.detach(), pooled) for zk in latents], 1)  # (B, K+1)
    # float32 under bf16 autocast: PPO's ratio exp(new - old) of log-probs summed over U or a chunk
    gauss = [(s.u.float(), s.u_mean.float(), s.u_log_std.float()) for s in steps]
    if action_mode == "mean":
        action_lp = torch.zeros(action.shape[0], n_exec, device=action.device)
    else:
        action_lp = head.step_log_prob(out.float(), action[:, :n_exec].float())  # (B, E), float32 as for u
    if reasoning_mode == "mean":
        u_lp = entropy = torch.zeros(action.shape[0], n_steps, device=action.device)
    else:
        u_lp = torch.stack([gaussian_log_prob(*g) for g in gauss], 1)
        entropy = torch.stack([gaussian_entropy(g[2]) for g in gauss], 1)
    return Decisions(
        u=torch.stack([s.u for s in steps], 1),
        action=action,
        u_log_prob=u_lp,  # (B, K)
        action_log_prob=action_lp,  # (B, E)
        u_log_std=torch.stack([g[2] for g in gauss], 1),  # (B, K, U)
        values=values,
        reasoning_entropy=entropy,  # (B, K)
        smoothness=torch.stack([s.dz.float().pow(2).mean(-1) for s in steps], 1),  # (B, K)
        z_final=z,
    )


def reasoning_rewards(dec: Decisions, cfg: PPOConfig) -> torch.Tensor:
    """(B, K) rewards of the reasoning decisions.

    reasoning_reward="paper": -lambda1 * H(pi_phi) - lambda2 * ||dz||^2 as the paper writes it (it
    *penalises* the entropy of pi_phi, "penalize excessive uncertainty in the reasoning update
    distribution"). A 64-d Gaussian narrower than sigma 0.242 has negative entropy, so that stream
    is positive and a success, which ends the episode, ends it: the return-maximising policy
    stops succeeding (issue 9, measured). "none" (default): zero; the two terms are loss terms.
    """
    if cfg.reasoning_reward == "none":
        return torch.zeros_like(dec.reasoning_entropy, dtype=torch.float32)
    return -cfg.entropy_coef * dec.reasoning_entropy.float() - cfg.smoothness_coef * dec.smoothness.float()


def decide(
    policy: AVAPolicy, obs: dict, n_steps: int, action_mode: str = "sample", reasoning_mode: str = "sample"
) -> Decisions:
    """Encode once (the model's context caches keys/values for all K iterations), then sample; differentiable."""
    with policy._autocast():
        ctx = policy.encode(check_observation(obs, policy.config, batched=True), carried=False)
        dec = unroll_decisions(
            policy.model,
            ctx,
            n_steps,
            policy.config.n_action_steps,
            action_mode=action_mode,
            reasoning_mode=reasoning_mode,
        )
    return Decisions(**{f.name: getattr(dec, f.name).float() for f in dataclasses.fields(dec)})


@torch.no_grad()
def sample_step(
    policy: AVAPolicy, obs: dict, n_steps: int, action_mode: str = "sample", reasoning_mode: str = "sample"
) -> Decisions:
    """decide() without autograd: a rollout's decisions."""
    return decide(policy, obs, n_steps, action_mode, reasoning_mode)


@torch.no_grad()
def state_value(policy: AVAPolicy, obs: dict) -> torch.Tensor:
    """(B,) V(z_0) of an observation: the bootstrap value after a rollout's last decision."""
    with policy._autocast():
        ctx = policy.encode(check_observation(obs, policy.config, batched=True), carried=False)
        return policy.model.critic(policy.model.init_latent(ctx), ctx.obs.pooled).float()


# ---------------------------------------------------------------------------- the rollout buffer
@dataclass
class Rollout:
    """T control steps of N envs; decision tensors are (T, N, K+1), observations (T, N, ...)."""

    obs: dict[str, torch.Tensor]  # policy inputs without "task": images, state, prev action/latent
    tasks: list[str]  # (N,) instruction of each env (an env keeps its task)
    u: torch.Tensor  # (T, N, K, U)
    action: torch.Tensor  # (T, N, H, A)
    log_prob: torch.Tensor  # (T, N, K+1), the action's over the actions executed
    values: torch.Tensor  # (T, N, K+1)
    rewards: torch.Tensor  # (T, N, K+1)
    dones: torch.Tensor  # (T, N) the episode ended while this step's chunk ran
    n_exec: torch.Tensor  # (T, N) env steps the chunk executed
    last_value: torch.Tensor  # (N,) V(z_0) after the last step
    reasoning_entropy: torch.Tensor  # (T, N, K)
    valid: torch.Tensor | None = None  # (T, N) steps the update uses (grouped: live, informative episodes)
    fixed_advantages: torch.Tensor | None = None  # (T, N) grouped mode: one advantage per episode
    success: torch.Tensor | None = None  # (N,) grouped mode: the env's one episode succeeded

    @classmethod
    def stack(
        cls,
        obs: list[dict],
        decisions: list[Decisions],
        task_rewards: list[torch.Tensor],
        dones: list[torch.Tensor],
        n_exec: list[torch.Tensor],
        tasks: list[str],
        last_value: torch.Tensor,
        cfg: PPOConfig,
    ) -> Rollout:
        """Lists over control steps (each entry batched over envs) -> one buffer."""
        dev = decisions[0].values.device
        rewards = [
            torch.cat([reasoning_rewards(d, cfg), r.to(dev, torch.float32)[:, None]], 1)
            for d, r in zip(decisions, task_rewards)
        ]  # (N, K+1) each

        def field(name: str) -> torch.Tensor:  # (T, N, ...)
            return torch.stack([getattr(d, name) for d in decisions])

        log_prob = torch.stack([d.log_prob(n.to(dev)) for d, n in zip(decisions, n_exec)])  # (T, N, K+1)
        return cls(
            obs={k: torch.stack([o[k] for o in obs]) for k in obs[0] if k != "task"},
            tasks=list(tasks),
            u=field("u"),
            action=field("action"),
            log_prob=log_prob,
            values=field("values"),
            rewards=torch.stack(rewards),
            dones=torch.stack(dones).to(dev, torch.float32),
            n_exec=torch.stack(n_exec).to(dev, torch.float32),
            last_value=last_value.to(dev),
            reasoning_entropy=field("reasoning_entropy"),
        )

    @property
    def n_steps(self) -> int:
        return self.u.shape[0] * self.u.shape[1]

    def usable_steps(self) -> torch.Tensor:
        """Flat indices (over T * N) of the control steps the update trains on."""
        if self.valid is None:
            return torch.arange(self.n_steps)
        return torch.nonzero(self.valid.flatten().cpu() > 0).flatten()

    def advantages(self, gamma: float, lam: float, lam_within: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
        """GAE over each env's flattened sequence u_0..u_{K-1}, a_t, u_0, ..: (T, N, K+1) twice.

        `lam` applies from one control step to the next and `lam_within` between the reasoning
        iterations of one step (1: lambda per control step; lam everywhere compounded it to
        0.95^7 per step, issue 9). An episode cut by max_episode_steps ends the sequence here; its
        bootstrap value was added to the last task reward at collection (EnvRunner.collect).
        """
        T, N, D = self.rewards.shape
        if self.fixed_advantages is not None:  # critic-free: every decision of an episode shares its advantage
            adv = self.fixed_advantages[..., None].expand(T, N, D).to(self.values)
            return adv, self.values  # value targets = the rollout's own values: the critic is not trained
        discounts = torch.ones_like(self.rewards)
        discounts[..., -1] = gamma**self.n_exec  # action decision -> the next step's first iteration
        dones = torch.zeros_like(self.rewards)
        dones[..., -1] = self.dones
        lams = torch.full_like(self.rewards, lam_within)
        lams[..., -1] = lam
        seq = lambda x: x.permute(0, 2, 1).reshape(T * D, N)  # noqa: E731  (T*(K+1), N) in decision order
        adv, ret = gae(seq(self.rewards), seq(self.values), seq(dones), seq(discounts), seq(lams), self.last_value)
        back = lambda x: x.reshape(T, D, N).permute(0, 2, 1)  # noqa: E731
        return back(adv), back(ret)

    def minibatch(self, idx: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor) -> dict:
        """Control steps idx (flat over T * N) with everything the loss needs."""
        N = len(self.tasks)
        flat = lambda x: x.flatten(0, 1)[idx.to(x.device)]  # noqa: E731
        obs = {k: flat(v) for k, v in self.obs.items()}
        obs["task"] = [self.tasks[i % N] for i in idx.tolist()]
        return {
            "obs": obs,
            "u": flat(self.u),
            "action": flat(self.action),
            "log_prob": flat(self.log_prob),
            "n_exec": flat(self.n_exec),
            "values": flat(self.values),
            "advantages": flat(advantages),
            "returns": flat(returns),
        }


# ---------------------------------------------------------------------------- the env loop
def task_reward(env_reward: np.ndarray, success: np.ndarray, cfg: PPOConfig) -> np.ndarray:
    """success_reward on the first success (it ends the episode), plus the scaled shaped reward."""
    r = cfg.success_reward * success.astype(np.float32)
    return r + cfg.shaped_scale * env_reward.astype(np.float32) if cfg.shaped_reward else r


def env_configs(
    policy: AVAPolicy, tasks: list[str], n_envs: int, rank: int, max_steps: int, group_size: int = 1
) -> list:
    """Tasks round-robin over every env (group of group_size envs) of every rank (rank r holds envs
    r*n .. r*n + n - 1)."""
    from avavla.envs import EnvConfig

    c, groups = policy.config, n_envs // group_size
    return [
        EnvConfig(
            task=tasks[(rank * groups + i // group_size) % len(tasks)],
            image_size=c.image_size,
            cameras=c.cameras,
            max_steps=max_steps,
        )
        for i in range(n_envs)
    ]


def episode_returns(rewards: torch.Tensor, n_execs: torch.Tensor, gamma: float) -> np.ndarray:
    """(T, N) rewards of each control step and the env steps it executed -> (N,) returns discounted by
    gamma per env step: a chunk's reward counts at its last executed step (where a success ends the
    episode), so an episode that succeeds at its L-th step returns gamma^(L-1) * success_reward."""
    elapsed = n_execs.double().cumsum(0)  # env steps done by the end of each chunk
    discount = gamma ** (elapsed - 1).clamp(min=0)
    return (rewards.double() * discount).sum(0).numpy()


SHAPED_REWARD_MAX = 10.0  # Meta-World v3's shaped rewards lie in [0, 10]; 10 inside the success region


def shaped_progress(shaped: np.ndarray) -> np.ndarray:
    """Shaped env rewards -> progress in [0, 1] (float64): failure_credit's score and potential_shaping's Phi."""
    return np.clip(np.asarray(shaped, np.float64) / SHAPED_REWARD_MAX, 0.0, 1.0)


def failure_credit(returns: np.ndarray, success: np.ndarray, best_shaped: np.ndarray, credit: float) -> np.ndarray:
    """(N,) episode returns with each failed episode's replaced by credit x its best shaped reward /
    SHAPED_REWARD_MAX: a near miss (reach 1 cm outside its radius scores ~9.8) outranks a wide one, where
    a success-only return scores every failure 0. Successes keep their return."""
    return np.where(np.asarray(success, bool), returns, credit * shaped_progress(best_shaped))


def potential_shaping(
    phi_before: np.ndarray, phi_after: np.ndarray, n_exec: np.ndarray, success: np.ndarray, gamma: float
) -> np.ndarray:
    """(N,) F = gamma^n_exec Phi(s') - Phi(s) of one control step (Ng et al. 1999), with Phi(s') = 0 where the
    step ended in success (the absorbing goal). Summed over an episode with the critic's per-env-step discount
    it telescopes to gamma^L Phi(s_L) - Phi(s_0): a policy's return moves by what its start and end are worth,
    so success-only returns still rank policies as before, but moving towards the goal pays at once."""
    after = np.where(np.asarray(success, bool), 0.0, np.asarray(phi_after, np.float64))
    return (gamma ** np.asarray(n_exec, np.float64) * after - np.asarray(phi_before, np.float64)).astype(np.float32)


def rloo_advantages(returns: np.ndarray, group_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(N,) episode returns in consecutive groups -> (advantage, informative) per episode:
    R_i minus the mean of the other episodes of its group (RLOO, Kool et al. 2019); a group whose
    returns are all equal is not informative (its advantages are 0 and it is dropped)."""
    r = np.asarray(returns, np.float64).reshape(-1, group_size)  # (groups, G)
    others = (r.sum(1, keepdims=True) - r) / (group_size - 1)
    informative = np.repeat(np.ptp(r, axis=1) > 0, group_size)
    return (r - others).reshape(-1), informative


class EnvRunner:
    """One rank's envs, stepped a chunk at a time; episodes carry over from one rollout to the next.

    Envs run with auto-reset disabled behind evaluation's EpisodeLatch, so an env whose episode
    ends mid-chunk stays frozen for the rest of the chunk and is reset before the next step.
    Episode seeds (< EVAL_SEED_OFFSET, never an evaluation layout) interleave ranks:
    seed + rank + world_size * (episodes this rank started).
    """

    def __init__(
        self,
        policy: AVAPolicy,
        tasks: list[str],
        cfg: PPOConfig,
        seed: int,
        rank: int = 0,
        world_size: int = 1,
        async_: bool = True,
        first_episode: int = 0,
        group_size: int | None = None,
    ):
        from avavla.envs.vector import make_vector_env
        from avavla.evaluation.evaluate import make_eval_env

        self.cfg, self.seed, self.rank, self.world, self.count = cfg, seed, rank, world_size, first_episode
        # envs per group of one task (env_configs), by default the config's group in grouped mode
        self.G = group_size or (cfg.group_size if cfg.advantage == "grouped" else 1)
        cfgs = env_configs(policy, tasks, cfg.n_envs, rank, cfg.max_episode_steps, self.G)
        self.env_tasks = [c.task for c in cfgs]  # the env name of each env (self.tasks: its instruction)
        self.venv = make_vector_env(
            cfgs, async_=async_, autoreset_mode=gym.vector.AutoresetMode.DISABLED, env_fn=make_eval_env
        )
        self.N, self.pcfg = cfg.n_envs, policy.config
        obs, info = self.venv.reset(seed=self.fresh_seeds(self.N))
        self.tasks = [str(t) for t in info["task"]]
        self.obs = obs
        self.prev_action = torch.zeros(self.N, self.pcfg.action_dim)
        self.prev_latent = torch.zeros(self.N, self.pcfg.latent_dim)
        self.ep_return, self.ep_length = np.zeros(self.N), np.zeros(self.N, int)
        self.ep_best = np.full(self.N, -np.inf)  # the best shaped env reward of each env's episode so far
        # Phi of each env's current state (potential_shaping): shaped reward / SHAPED_REWARD_MAX of the last step,
        # NaN after a reset (the env gives no reward there; the first step's Phi stands in for Phi(s_0))
        self.phi = np.full(self.N, np.nan)

    def fresh_seeds(self, n: int) -> list[int]:
        """n new training episode seeds of this rank (see the class docstring)."""
        seeds = [(self.seed + self.rank + self.world * (self.count + i)) % EVAL_SEED_OFFSET for i in range(n)]
        self.count += n
        return seeds

    def _group_seeds(self) -> list[int]:
        """One fresh seed per group, repeated for its G envs: the episodes of a group start alike."""
        return [s for s in self.fresh_seeds(self.N // self.G) for _ in range(self.G)]

    def policy_obs(self) -> dict:
        """The current observation in the policy's input format (batched over envs, CPU tensors)."""
        obs = {image_key(c): torch.from_numpy(np.ascontiguousarray(self.obs[image_key(c)])) for c in self.pcfg.cameras}
        obs["observation.state"] = torch.from_numpy(np.asarray(self.obs["observation.state"], np.float32))
        if "action" in self.pcfg.history:
            obs[PREV_ACTION] = self.prev_action.clone()
        if "latent" in self.pcfg.history:
            obs[PREV_LATENT] = self.prev_latent.clone()
        obs["task"] = list(self.tasks)
        return obs

    def execute(self, chunk: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        """Run an (N, E, A) chunk; (task reward, ended, n_exec, finished episodes) per env.
        self.truncated says which ended by the step limit rather than by success."""
        reward, ended, n_exec = np.zeros(self.N, np.float32), np.zeros(self.N, bool), np.zeros(self.N, int)
        success = np.zeros(self.N, bool)
        first, last = np.zeros(self.N), np.zeros(self.N)  # Phi after the chunk's first and last live steps
        for j in range(chunk.shape[1]):
            self.obs, r, _, _, info = self.venv.step(np.clip(chunk[:, j], -1.0, 1.0))
            r, live = np.asarray(r, np.float64), ~ended
            phi = shaped_progress(r)
            first, last = (phi if j == 0 else first), np.where(live, phi, last)
            won = np.asarray(info["episode_success"], bool) & live
            reward += np.where(live, task_reward(r, won, self.cfg), 0.0)
            self.ep_best = np.where(live, np.maximum(self.ep_best, r), self.ep_best)
            n_exec += live
            success |= won
            ended |= np.asarray(info["episode_end"], bool)
        self.ep_return += reward  # the task return: logged episode returns leave the shaping out
        self.ep_length += n_exec
        if self.cfg.potential_shaping:
            before = np.where(np.isnan(self.phi), first, self.phi)
            reward = reward + potential_shaping(before, last, n_exec, success, self.cfg.gamma)
        self.phi = last
        self.truncated = ended & ~success
        finished = [
            {
                "return": float(self.ep_return[i]),
                "success": bool(success[i]),
                "length": int(self.ep_length[i]),
                "best_shaped_reward": float(self.ep_best[i]),
                "task": self.env_tasks[i],
            }
            for i in np.flatnonzero(ended)
        ]
        return reward, ended, n_exec, finished

    def next_history(self, chunk: np.ndarray, z_final: torch.Tensor, ended: np.ndarray, n_exec: np.ndarray) -> None:
        """h_{t-1} for the next step (the last executed action, z_K); reset the envs that ended."""
        last = torch.from_numpy(chunk[np.arange(self.N), np.maximum(n_exec, 1) - 1].astype(np.float32))
        self.prev_action, self.prev_latent = last, z_final.float().cpu()
        if ended.any():
            self.reset_envs(ended, self.fresh_seeds(int(ended.sum())))

    def reset_envs(self, mask: np.ndarray, seeds: list[int]) -> None:
        """Start new episodes in the envs where mask (N,) is set, with seeds in their order."""
        seeds_it = iter(seeds)
        self.obs, _ = self.venv.reset(
            seed=[next(seeds_it) if m else None for m in mask], options={"reset_mask": mask.copy()}
        )
        self.prev_action[mask], self.prev_latent[mask] = 0.0, 0.0
        self.ep_return[mask], self.ep_length[mask], self.ep_best[mask] = 0.0, 0, -np.inf
        self.phi[mask] = np.nan

    def collect(self, policy: AVAPolicy) -> tuple[Rollout, list[dict], int]:
        """cfg.rollout_steps control steps with sampled u and actions: (rollout, finished episodes, env steps)."""
        cfg, E = self.cfg, self.pcfg.n_action_steps
        obs, decisions, rewards, dones, n_execs, episodes = [], [], [], [], [], []
        for _ in range(cfg.rollout_steps):
            obs.append(self.policy_obs())
            dec = sample_step(policy, obs[-1], cfg.reasoning_steps, cfg.rollout_actions, cfg.rollout_reasoning)
            chunk = policy.normalizer.unaction(dec.action[:, :E]).cpu().numpy()  # (N, E, A) env units
            reward, ended, n_exec, finished = self.execute(chunk)
            if cfg.bootstrap_truncated and self.truncated.any():  # a time limit is not a failure state:
                value = state_value(policy, self.policy_obs()).cpu().numpy()  # V(last frame), SB3's fix
                reward = reward + np.where(self.truncated, cfg.gamma**n_exec * value, 0.0).astype(np.float32)
            self.next_history(chunk, dec.z_final, ended, n_exec)
            decisions.append(dec)
            rewards.append(torch.from_numpy(reward))
            dones.append(torch.from_numpy(ended))
            n_execs.append(torch.from_numpy(n_exec))
            episodes += finished
        last_value = state_value(policy, self.policy_obs())
        rollout = Rollout.stack(obs, decisions, rewards, dones, n_execs, self.tasks, last_value, cfg)
        return rollout, episodes, int(sum(int(n.sum()) for n in n_execs))

    def collect_groups(self, policy: AVAPolicy) -> tuple[Rollout, list[dict], int]:
        """Grouped mode: every env runs one whole episode from its group's seed; RLOO advantages."""
        cfg, E = self.cfg, self.pcfg.n_action_steps
        self.obs, _ = self.venv.reset(seed=self._group_seeds())
        self.prev_action.zero_(), self.prev_latent.zero_()
        self.ep_return[:], self.ep_length[:], self.ep_best[:], self.phi[:] = 0.0, 0, -np.inf, np.nan
        obs, decisions, rewards, dones, n_execs, alive, episodes = [], [], [], [], [], [], []
        live, success, best = np.ones(self.N, bool), np.zeros(self.N, bool), np.zeros(self.N)
        for _ in range(-(-cfg.max_episode_steps // E)):
            obs.append(self.policy_obs())
            dec = sample_step(policy, obs[-1], cfg.reasoning_steps, cfg.rollout_actions, cfg.rollout_reasoning)
            chunk = policy.normalizer.unaction(dec.action[:, :E]).cpu().numpy()  # (N, E, A)
            reward, ended, n_exec, finished = self.execute(chunk)
            alive.append(torch.from_numpy(live.copy()))
            decisions.append(dec)
            rewards.append(torch.from_numpy(np.where(live, reward, 0.0).astype(np.float32)))  # a frozen env
            dones.append(torch.from_numpy(ended & live))  # replays its last (successful) step: no reward again
            n_execs.append(torch.from_numpy(np.where(live, n_exec, 0)))
            for e, i in zip(finished, np.flatnonzero(ended)):
                if live[i]:
                    episodes.append(e)
                    success[i], best[i] = e["success"], e["best_shaped_reward"]
            live &= ~ended
            if not live.any():
                break
        self.prev_action.zero_(), self.prev_latent.zero_()
        returns = episode_returns(torch.stack(rewards), torch.stack(n_execs), cfg.group_gamma)  # (N,)
        if cfg.failure_credit:
            returns = failure_credit(returns, success, best, cfg.failure_credit)
        adv, informative = rloo_advantages(returns, self.G)
        valid = torch.stack(alive).float() * torch.from_numpy(informative).float()  # (T, N)
        rollout = Rollout.stack(obs, decisions, rewards, dones, n_execs, self.tasks, torch.zeros(self.N), cfg)
        rollout.valid = valid.to(rollout.values.device)
        rollout.fixed_advantages = torch.from_numpy(adv).float()[None].expand_as(valid).to(rollout.values.device)
        rollout.success = torch.from_numpy(success)
        return rollout, episodes, int(sum(int(n.sum()) for n in n_execs))

    def close(self) -> None:
        self.venv.close()
