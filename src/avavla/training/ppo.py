"""Stage 3 (paper appendix, "Joint RL Fine-tuning"): PPO over reasoning updates and action chunks.

Read top to bottom like CleanRL's ppo_continuous_action.py: rollout (ppo_rollout.EnvRunner),
GAE over the flattened decision sequence (gae.gae), then epochs of minibatches of control steps
with the clipped objective on both decision types and a value loss on every latent state.

Everything of the policy trains (encoder, latent init, pi_phi, f_theta, action head) at
lr_policy, the critic at lr_critic with its own optimiser; the exit gate does not (Stage 4
calibrates it). Under torchrun each rank runs its own envs and DDP averages the gradients.
With ppo.self_imitation_steps, supervised steps on the policy's own successful episodes follow
each update (training/self_imitation.py).
"""

from __future__ import annotations

import dataclasses
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator

import numpy as np
import torch
from torch import nn

from avavla.policy import AVAPolicy
from avavla.policy.inputs import check_observation
from avavla.training.branch import BranchRunner, branch_iteration
from avavla.training.config import TRAINED_MODULES, PPOConfig
from avavla.training.ppo_rollout import Decisions, EnvRunner, Rollout, unroll_decisions
from avavla.training.run import StageRun, clip_and_step, frozen
from avavla.training.self_imitation import SuccessReplay
from avavla.training.supervised import EMA
from avavla.utils.threads import torch_threads


# ---------------------------------------------------------------------------- the loss
def ppo_terms(new: Decisions, mb: dict, cfg: PPOConfig, critic_only: bool = False) -> tuple[dict, dict]:
    """(loss terms by name, already weighted: the caller sums them; detached stats) of a minibatch.

    With reasoning_reward="none" (default) the entropy and smoothness terms are the regularisers
    of docs/architecture.md, section 2, and pi_phi's log sigma is held above log_std_floor; with
    "paper" they are also the direct gradient of the paper's reward, which depends on the weights
    through H(pi_phi(. | z_k)) and dz where the score-function term does not see it. Note the sign: the
    paper penalises pi_phi's entropy (denoising) where PPO usually adds an entropy bonus.
    Mean-action rollouts leave the action decision out of the clipped objective (it has no
    probability); its reward still reaches the reasoning decisions through GAE.
    critic_only: the value loss alone (the critic's warm-up iterations).
    """
    value_loss = 0.5 * (new.values.float() - mb["returns"]).pow(2).mean()
    if critic_only:
        return {"value": cfg.value_coef * value_loss}, {"value_loss": value_loss.detach()}
    if cfg.rollout_reasoning == "mean":  # the action chunk is the only stochastic decision
        decisions = slice(-1, None)
    else:  # mean actions: the reasoning updates alone
        decisions = slice(None, -1) if cfg.rollout_actions == "mean" else slice(None)
    logratio = (new.log_prob(mb["n_exec"]).float() - mb["log_prob"])[:, decisions]  # (M, K+1) or (M, K)
    ratio = logratio.exp()
    adv = mb["advantages"][:, decisions]
    # normalised per minibatch, as in CleanRL; one decision alone (a minibatch of one control step when the
    # chunk is the only decision) has no std: its centred advantage is 0 either way, never NaN
    if cfg.norm_adv:
        adv = (adv - adv.mean()) / ((adv.std() if adv.numel() > 1 else 0.0) + 1e-8)
    policy_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - cfg.clip, 1 + cfg.clip)).mean()
    entropy = new.reasoning_entropy.float().mean()
    smoothness = new.smoothness.float().mean()
    below_floor = torch.relu(cfg.log_std_floor - new.u_log_std.float()).pow(2).mean()
    terms = {
        "policy": policy_loss,
        "value": cfg.value_coef * value_loss,
        "reasoning_entropy": cfg.entropy_coef * entropy,
        "smoothness": cfg.smoothness_coef * smoothness,
        "log_std_floor": cfg.log_std_floor_coef * below_floor,
    }
    with torch.no_grad():
        stats = {
            "policy_loss": policy_loss,
            "value_loss": value_loss,
            "reasoning_entropy": entropy,
            "smoothness": smoothness,
            "approx_kl": ((ratio - 1) - logratio).mean(),  # the k3 estimator
            "clipfrac": ((ratio - 1).abs() > cfg.clip).float().mean(),
            "u_log_std": new.u_log_std.float().mean(),
        }
    stats = {k: v.detach() for k, v in stats.items()}
    return terms, stats


class PPOLoss(nn.Module):
    """forward(minibatch, bc_batch) -> (terms, stats); run.wrap puts DDP around this module."""

    def __init__(self, policy: AVAPolicy, cfg: PPOConfig):
        super().__init__()
        self.policy, self.cfg = policy, cfg

    def forward(
        self,
        mb: dict | None,
        bc_batch: dict | None = None,
        critic_only: bool = False,
        replay_batch: dict | None = None,
    ) -> tuple[dict, dict]:
        """mb None: the supervised terms alone (the self-imitation steps)."""
        policy, cfg = self.policy, self.cfg
        terms, stats = {}, {}
        if mb is not None:
            terms, stats = self._ppo_terms(mb, critic_only)
        if bc_batch is not None and not critic_only:  # against collapse: the action loss on demonstrations
            bc_loss = policy(bc_batch, u_mode="mean")[0]
            terms["bc"], stats["bc_loss"] = cfg.bc_coef * bc_loss, bc_loss.detach()
        if replay_batch is not None and not critic_only:  # the same loss on the policy's own successes
            sil_loss = policy(replay_batch, u_mode="mean")[0]
            terms["self_imitation"], stats["self_imitation_loss"] = sil_loss, sil_loss.detach()
        return terms, stats

    def _ppo_terms(self, mb: dict, critic_only: bool) -> tuple[dict, dict]:
        policy, cfg = self.policy, self.cfg
        with policy._autocast():
            ctx = policy.encode(check_observation(mb["obs"], policy.config, batched=True), carried=False)
            new = unroll_decisions(
                policy.model,
                ctx,
                cfg.reasoning_steps,
                policy.config.n_action_steps,
                u=mb["u"],
                action=mb["action"],
                action_mode=cfg.rollout_actions,
                reasoning_mode=cfg.rollout_reasoning,
            )
        return ppo_terms(new, mb, cfg, critic_only)


# ---------------------------------------------------------------------------- the update
def make_optimizers(policy: AVAPolicy, cfg: PPOConfig) -> tuple[dict, dict]:
    """({name: optimiser}, {name: params}): the policy at lr_policy (ppo.optimizer), the critic at lr_critic (Adam).

    Call with the exit gate frozen: parameters without requires_grad are left out.
    """
    critic = [p for p in policy.model.critic.parameters() if p.requires_grad]
    ids = {id(p) for p in critic}
    rest = [p for p in policy.parameters() if p.requires_grad and id(p) not in ids]
    params = {"policy_optimizer": rest, "critic_optimizer": critic}
    optimizers: dict = {"critic_optimizer": torch.optim.Adam(critic, lr=cfg.lr_critic, eps=1e-5)}  # eps as CleanRL
    if cfg.optimizer == "sgd":
        optimizers["policy_optimizer"] = torch.optim.SGD(rest, lr=cfg.lr_policy, momentum=0.9)
    else:
        optimizers["policy_optimizer"] = torch.optim.Adam(rest, lr=cfg.lr_policy, eps=1e-5)
    return optimizers, params


def untrained_modules(policy: AVAPolicy, cfg: PPOConfig) -> list[nn.Module]:
    """The policy's modules that ppo.trained leaves out of Stage 3 (the critic always trains)."""
    keep = {*TRAINED_MODULES[cfg.trained], "critic"}
    return [m for name, m in policy.model.named_children() if name not in keep]


def explained_variance(values: torch.Tensor, returns: torch.Tensor) -> float:
    """1 - Var(returns - values) / Var(returns) over every decision; nan when returns are constant."""
    var = returns.float().var()
    return float("nan") if var == 0 else float(1 - (returns - values).float().var() / var)


def _mean_over_ranks(x: torch.Tensor) -> float:
    """x's mean over torchrun ranks (x itself on one process): every rank takes the same decision."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        x = x.detach().clone()
        torch.distributed.all_reduce(x)
        x /= torch.distributed.get_world_size()
    return float(x)


def ppo_update(
    loss_fn: nn.Module,
    optimizers: dict,
    params: dict,
    rollout: Rollout,
    cfg: PPOConfig,
    demos: Iterator[dict] | None = None,
    critic_only: bool = False,
    ema: EMA | None = None,
) -> dict:
    """cfg.epochs passes over minibatches of cfg.minibatch_size control steps; mean stats by name.
    critic_only: the critic learns, the policy does not move (warm-up of a fresh critic).
    ema: updated after every policy step."""
    advantages, returns = rollout.advantages(cfg.gamma, cfg.gae_lambda, cfg.lambda_within_step)  # (T, N, K+1)
    stats = defaultdict(list)
    stepping = {k: v for k, v in optimizers.items() if not critic_only or k == "critic_optimizer"}
    n_steps, stopped = 0, False
    usable = rollout.usable_steps()
    for _ in range(cfg.epochs):
        for idx in usable[torch.randperm(len(usable))].split(cfg.minibatch_size) if len(usable) else ():
            terms, mb_stats = loss_fn(
                rollout.minibatch(idx, advantages, returns),
                next(demos) if demos is not None and not critic_only else None,
                critic_only,
            )
            sum(terms.values()).backward()  # on every rank before the decision below: DDP syncs in backward
            for k, v in mb_stats.items():
                stats[k].append(float(v))
            if (
                cfg.target_kl is not None
                and not critic_only
                and _mean_over_ranks(mb_stats["approx_kl"]) > cfg.target_kl
            ):
                stopped = True
                for optimizer in optimizers.values():
                    optimizer.zero_grad(set_to_none=True)
                break
            for name, optimizer in stepping.items():
                stats[name.replace("optimizer", "grad_norm")].append(
                    clip_and_step(optimizer, params[name], cfg.grad_clip)
                )
            if ema is not None and not critic_only:
                ema.update()
            n_steps += 1
        if stopped:
            break
    out = {f"losses/{k}": float(np.mean(v)) for k, v in stats.items()}
    out["charts/update_steps"] = n_steps  # optimiser steps this update took
    out["charts/update_stopped_early"] = float(stopped)  # target_kl ended it
    out["losses/explained_variance"] = explained_variance(rollout.values, returns)
    out["charts/trained_steps_fraction"] = len(usable) / rollout.n_steps
    return out


def self_imitation_update(
    loss_fn: nn.Module,
    optimizers: dict,
    params: dict,
    replay: SuccessReplay,
    cfg: PPOConfig,
    demos: Iterator[dict] | None = None,
    augment: Callable[[dict], dict] | None = None,
    ema: EMA | None = None,
) -> dict:
    """cfg.self_imitation_steps policy-optimiser steps on replay batches of cfg.minibatch_size (augmented when
    augment is given; and a demo batch each when demos are given); every rank steps alike, or none does while
    any rank's replay is empty. ema: updated after every step."""
    out = {"charts/replay_decisions": len(replay), "charts/replay_episodes": replay.episodes}
    if not cfg.self_imitation_steps or _mean_over_ranks(torch.tensor(float(len(replay) > 0))) < 1:
        return out
    losses = []
    for _ in range(cfg.self_imitation_steps):
        demo = next(demos) if demos is not None else None
        batch = replay.sample(cfg.minibatch_size)
        terms, stats = loss_fn(None, demo, False, augment(batch) if augment is not None else batch)
        sum(terms.values()).backward()
        clip_and_step(optimizers["policy_optimizer"], params["policy_optimizer"], cfg.grad_clip)
        if ema is not None:
            ema.update()
        losses.append(float(stats["self_imitation_loss"]))
    out["losses/self_imitation_loss"] = float(np.mean(losses))
    return out


# ---------------------------------------------------------------------------- the stage
def episode_metrics(episodes: list[dict]) -> dict:
    """Over the episodes that finished this iteration (none: no keys, rather than a NaN), and the
    success rate of each task among them (charts/success_rate/<task>) when there is more than one."""
    out = {"charts/episodes": len(episodes)}
    if episodes:
        out["charts/success_rate"] = float(np.mean([e["success"] for e in episodes]))
        out["charts/episode_return"] = float(np.mean([e["return"] for e in episodes]))
        out["charts/episode_length"] = float(np.mean([e["length"] for e in episodes]))
    misses = [e["best_shaped_reward"] for e in episodes if not e["success"] and "best_shaped_reward" in e]
    if misses:  # how close the failures came: the env's best shaped reward (10 = inside the success region)
        out["charts/failure_best_shaped_reward"] = float(np.mean(misses))
    by_task = defaultdict(list)
    for e in episodes:  # EnvRunner.execute names every finished episode's task
        by_task[e["task"]].append(e["success"])
    if len(by_task) > 1:
        out.update({f"charts/success_rate/{t}": float(np.mean(v)) for t, v in sorted(by_task.items())})
    return out


def train_iteration(
    policy: AVAPolicy,
    loss_fn: nn.Module,
    optimizers: dict,
    params: dict,
    envs: EnvRunner,
    cfg: PPOConfig,
    demos: Iterator[dict] | None,
    world_size: int = 1,
    critic_only: bool = False,
    replay: SuccessReplay | None = None,
    augment: Callable[[dict], dict] | None = None,
    ema: EMA | None = None,
) -> tuple[dict, int]:
    """One rollout (eval mode, no grad) and one update (train mode): (metrics, env steps on this rank);
    with a replay, its successful episodes join it and the self-imitation steps follow the update."""
    t0 = time.perf_counter()
    policy.eval()
    rollout, episodes, env_steps = envs.collect_groups(policy) if cfg.advantage == "grouped" else envs.collect(policy)
    t1 = time.perf_counter()
    policy.train()
    metrics = ppo_update(loss_fn, optimizers, params, rollout, cfg, demos, critic_only, ema)
    if replay is not None and rollout.success is not None:
        replay.add(rollout, rollout.success, policy.normalizer.unaction)
        metrics.update(self_imitation_update(loss_fn, optimizers, params, replay, cfg, demos, augment, ema))
    for optimizer in optimizers.values():
        optimizer.zero_grad(set_to_none=True)  # a critic-only update leaves the policy's gradients behind
    t2 = time.perf_counter()
    metrics.update(episode_metrics(episodes))
    metrics.update(
        {
            "charts/SPS": env_steps * world_size / (t2 - t0),  # env steps per second of this iteration
            "charts/rollout_SPS": env_steps * world_size / (t1 - t0),
            "charts/mean_reasoning_iterations": float(cfg.reasoning_steps),  # fixed K: no gate in Stage 3
            "charts/reasoning_reward": float(rollout.rewards[..., :-1].mean()),
            "charts/critic_only": float(critic_only),
        }
    )
    if policy.config.action_head == "gaussian":
        metrics["charts/action_log_std"] = float(policy.model.action_head.log_std.detach().mean())
    return metrics, env_steps


def check_ppo(policy: AVAPolicy, cfg: PPOConfig, tasks: list[str], demos) -> None:
    if policy.config.action_head == "l1" and cfg.estimator == "ppo":  # branch rollouts need only the mean
        raise ValueError(
            "PPO samples action chunks and needs their log-probabilities, but action_head='l1' is "
            "deterministic; train from Stage 1 on with model.action_head='gaussian' "
            "(`--set model.action_head=gaussian`)"
        )
    for name in ("iterations", "n_envs", "rollout_steps", "reasoning_steps", "minibatch_size", "epochs"):
        if name == "epochs" and cfg.epochs == 0 and cfg.self_imitation_steps:
            continue  # no policy-gradient step: the self-imitation ablation
        if getattr(cfg, name) < 1:
            hint = " (or 0 with ppo.self_imitation_steps > 0: self-imitation alone)" if name == "epochs" else ""
            raise ValueError(f"ppo.{name}={getattr(cfg, name)} must be >= 1{hint}")
    if not tasks:
        raise ValueError("tasks is empty; give at least one Meta-World task for the rollouts")
    if cfg.bc_coef > 0 and demos is None:
        raise ValueError(f"ppo.bc_coef={cfg.bc_coef} > 0 needs demos (an iterable of training batches)")


def _cycle(demos: Iterable[dict]) -> Iterator[dict]:
    while True:
        empty = True
        for batch in demos:
            empty = False
            yield batch
        if empty:
            raise ValueError("demos yielded no batch")


def set_action_log_std(policy: AVAPolicy, cfg: PPOConfig) -> None:
    """Start Stage 3 from cfg.action_log_std (a fresh run only: a resumed one keeps what PPO learnt)."""
    if cfg.action_log_std is None:
        return
    head = policy.model.action_head
    if head.kind != "gaussian":
        raise ValueError(f"ppo.action_log_std needs model.action_head='gaussian', not {head.kind!r}")
    with torch.no_grad():
        head.log_std.fill_(cfg.action_log_std)


def make_runner(
    policy: AVAPolicy, tasks: list[str], cfg: PPOConfig, run: StageRun, async_envs: bool, start: int
) -> EnvRunner | BranchRunner:
    """This rank's envs for cfg.estimator, with fresh episode seeds after a resume at iteration start."""
    if cfg.estimator == "branch":
        if run.dist.world_size > 1:  # its surrogate backpropagates outside the DDP-wrapped loss
            raise ValueError("ppo.estimator='branch' runs on one process; launch it without torchrun")
        first = start * cfg.branch_pairs * 2
        return BranchRunner(
            policy, tasks, cfg, run.seed, cfg.branch_sigma, cfg.branch_window, cfg.branch_max, async_envs, first
        )
    first = start * cfg.n_envs * cfg.rollout_steps
    return EnvRunner(policy, tasks, cfg, run.seed, run.dist.rank, run.dist.world_size, async_envs, first)


def run_ppo(
    policy: AVAPolicy,
    cfg: PPOConfig,
    run: StageRun,
    tasks: list[str],
    demos: Iterable[dict] | None = None,
    async_envs: bool = True,
    augment: Callable[[dict], dict] | None = None,
) -> dict:
    """Train `policy` in place for cfg.iterations (resuming a killed run of this stage); last metrics.

    The caller loads the policy from run.dir / "policy" when resuming; here the optimisers, EMA, RNG
    and iteration come back. async_envs=False steps the envs in-process (tests). augment maps a
    supervised batch (demos, replay) to an augmented copy (ppo.augment; the pipeline builds it).
    """
    if cfg.reasoning_steps == 0:  # default: the policy's K_max
        cfg = dataclasses.replace(cfg, reasoning_steps=policy.max_steps)
    check_ppo(policy, cfg, tasks, demos)
    status = run.status()
    if status and status["done"]:
        return dict(status.get("metrics", {}))
    # g_omega is calibrated in Stage 4, not trained here; ppo.trained may leave out more
    with frozen(policy.model.exit_gate, *untrained_modules(policy, cfg)), torch_threads(cfg.torch_threads):
        optimizers, params = make_optimizers(policy, cfg)
        ema = EMA(params["policy_optimizer"], cfg.ema_decay)
        objects = {**optimizers, "ema": ema} if ema.enabled else optimizers
        start = run.resume(objects) if status else 0
        if not status:
            set_action_log_std(policy, cfg)
        # every rank was seeded alike for identical weights, and a resume restores rank 0's RNG:
        # reseed so each rank (and each resumed segment) samples its own u and action noise
        torch.manual_seed(run.rank_seed + 7919 * start)
        env_steps = int((status or {}).get("metrics", {}).get("charts/env_steps", 0))
        loss_fn = run.wrap(PPOLoss(policy, cfg))
        bc = _cycle(demos) if cfg.bc_coef > 0 else None
        if bc is not None and augment is not None:
            bc = map(augment, bc)
        replay = None
        if cfg.self_imitation_steps:
            replay = SuccessReplay(cfg.self_imitation_capacity, policy.config.chunk_size)
        envs = make_runner(policy, tasks, cfg, run, async_envs, start)
        metrics: dict = {}
        try:
            with run.progress(cfg.iterations, initial=start) as bar:
                for it in range(start, cfg.iterations):
                    if isinstance(envs, BranchRunner):
                        metrics, steps = branch_iteration(policy, loss_fn, optimizers, params, envs, cfg, bc, ema)
                    else:
                        metrics, steps = train_iteration(
                            policy,
                            loss_fn,
                            optimizers,
                            params,
                            envs,
                            cfg,
                            bc,
                            run.dist.world_size,
                            critic_only=cfg.advantage == "gae" and it < cfg.critic_warmup_iterations,
                            replay=replay,
                            augment=augment,
                            ema=ema,  # a disabled EMA's update is a no-op
                        )
                    env_steps += steps * run.dist.world_size
                    metrics["charts/env_steps"] = env_steps
                    step = it + 1
                    bar.update(1)
                    bar.set_postfix(
                        kl=f"{metrics.get('losses/approx_kl', float('nan')):.4f}", sps=f"{metrics['charts/SPS']:.0f}"
                    )
                    if step % cfg.log_every == 0 or step == cfg.iterations:
                        run.log(step, metrics)
                    # the snapshot first: a kill between the two then leaves it, not a checkpoint past it
                    if cfg.snapshot_every and step % cfg.snapshot_every == 0 and step < cfg.iterations:
                        with ema.averaged():  # the weights the stage would save if it ended here
                            run.snapshot(policy, step, env_steps)
                    if step % cfg.ckpt_every == 0 and step < cfg.iterations:
                        run.save(policy, step, done=False, objects=objects, metrics=metrics)
        finally:
            envs.close()
        if ema.enabled:
            ema.copy_to_params()  # the average is the stage's policy
        run.save(policy, cfg.iterations, done=True, objects=objects, metrics=metrics)
    return metrics
