"""Typed configuration of the four training stages (paper appendix, Training Procedure).

Presets: `small` (default: a 2-core CPU, minutes per stage), `paper` (the appendix's PPO table
and step counts), `tiny` (tests). Every field is a flag of `avavla train` (tyro reads the
comment beside it as its help): `--bc.steps 200`, or in the compact form `--set bc.steps=200`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from avavla.config import AVAConfig, config_class, config_for_policy, policy_name
from avavla.utils.io import atomic_write_text
from avavla.utils.names import lookup, unknown_name_error

STAGES = ("bc", "warmup", "ppo", "calibrate")
SAMPLING = ("frames", "tasks")  # DataConfig.sampling
# the stages each policy has: warmup, PPO and calibration act on AVA-VLA's latent loop and exit gate
POLICY_STAGES = {"ava": STAGES, "cot": ("bc",)}
OutDir = Annotated[str, tyro.conf.arg(aliases=("--out",))]  # `avavla train --out DIR` for short


@dataclass
class DataConfig:
    """The demonstrations every stage reads."""

    root: str = "data/demo"  # dataset folder written by `avavla collect`
    val_fraction: float = 0.1  # episodes held out per task (calibration, validation); fixed in the run's split.json
    num_workers: int = 0  # DataLoader workers (the loader decodes images once, in memory)
    # "frames": every training frame equally likely (tasks with long demos dominate); "tasks": every
    # task equally likely, frames uniform within it (short-demo tasks such as reach drawn more often)
    sampling: str = "frames"
    # a task's share of the batches times this factor (the others keep 1), keyed by env task name or
    # instruction, e.g. {"reach-v3": 2.0}: more updates for the tasks that stay hard, without more data
    task_weights: dict[str, float] = field(default_factory=dict)
    # datasets made elsewhere (lerobot/libero_*, lerobot/metaworld_mt50; docs/lerobot_datasets.md): the
    # dataset's key -> the key the policy reads, as LeRobot's --rename_map, e.g.
    # {"observation.image": "observation.images.corner2"}
    rename_map: dict[str, str] = field(default_factory=dict)
    resize_images: bool = False  # bring every camera to model.image_size as it is decoded (else sizes must match)
    # DART noise `avavla collect --config` collects data.root with (its --action-noise: noisy executed expert
    # actions, clean labels); training reads whatever data.root holds
    action_noise: float = 0.0

    def __post_init__(self):
        if self.sampling not in SAMPLING:
            raise ValueError(f"data.sampling={self.sampling!r}; expected one of {list(SAMPLING)}")
        bad = {k: v for k, v in self.task_weights.items() if not (isinstance(v, (int, float)) and 0 < v < math.inf)}
        if bad:
            raise ValueError(f"data.task_weights={bad}: expected a factor > 0 (finite) per task")
        if not self.action_noise >= 0.0:
            raise ValueError(f"data.action_noise={self.action_noise}; expected a std >= 0 (0: clean demonstrations)")


@dataclass
class SupervisedConfig:
    """Stage 1 (BC) and Stage 2 (latent warmup) share this shape."""

    steps: int = 1500  # optimiser steps
    batch_size: int = 64  # per rank
    lr: float = 3e-4  # peak learning rate (AdamW)
    weight_decay: float = 1e-4  # AdamW weight decay
    lr_warmup_steps: int = 100  # linear warm-up (capped at steps), then cosine decay to lr * min_lr_ratio
    min_lr_ratio: float = 0.1  # the cosine schedule ends at lr * this
    grad_clip: float = 1.0  # global grad-norm clip
    smoothness: float = 0.0  # lambda2 on ||z_{k+1} - z_k||^2 / latent_dim (Stage 2: 0.1)
    u_mode: str = "zero"  # update actions: "zero" (Stage 1), "sample" or "mean" (Stage 2)
    augment_shift: int = 4  # DrQ random shift of every image by up to +-this many pixels (0: off)
    paraphrase: bool = True  # each sample's instruction drawn from its task's training wordings (envs/wordings.py)
    word_dropout: float = 0.1  # probability of dropping each instruction word
    ema_decay: float = 0.999  # EMA of the trained weights, saved as the stage's policy (0: off)
    log_every: int = 25  # steps between log.jsonl lines
    ckpt_every: int = 250  # steps between resumable checkpoints

    def __post_init__(self):
        if self.u_mode not in ("zero", "sample", "mean"):
            lookup("u_mode", self.u_mode, dict.fromkeys(("zero", "sample", "mean")))
        if not 0.0 <= self.ema_decay < 1.0 or not 0.0 <= self.word_dropout < 1.0 or self.augment_shift < 0:
            raise ValueError(
                f"need 0 <= ema_decay < 1, 0 <= word_dropout < 1, augment_shift >= 0; got "
                f"ema_decay={self.ema_decay}, word_dropout={self.word_dropout}, "
                f"augment_shift={self.augment_shift}"
            )
        if self.steps < 0 or self.batch_size < 1:
            raise ValueError(
                f"need steps >= 0 and batch_size >= 1, got steps={self.steps}, batch_size={self.batch_size}"
            )


# ppo.trained -> the AVAModel modules Stage 3 updates besides the critic
TRAINED_MODULES = {
    "all": ("encoder", "init", "reasoning_policy", "transition", "action_head"),
    "action_head": ("action_head",),
    "reasoning": ("init", "reasoning_policy", "transition"),
}


@dataclass
class PPOConfig:
    """Stage 3: joint PPO on task reward with entropy and smoothness terms (paper Table: PPO)."""

    iterations: int = 20  # rollout + update rounds
    n_envs: int = 4  # Meta-World envs per rank
    rollout_steps: int = 64  # control steps per env per iteration
    reasoning_steps: int = 0  # fixed K during rollouts (the gate is not used in Stage 3); 0 = model max_steps
    lr_policy: float = 3e-5  # Adam learning rate of everything but the critic
    lr_critic: float = 1e-4  # Adam learning rate of the critic V(z)
    clip: float = 0.2  # PPO ratio clip epsilon
    gamma: float = 0.99  # across control steps; 1 within one step's reasoning iterations
    gae_lambda: float = 0.95  # GAE lambda across control steps
    entropy_coef: float = 0.01  # lambda1 on H(pi_phi): a loss term (default) or the paper's reward
    smoothness_coef: float = 0.1  # lambda2 on ||dz||^2 / latent_dim: a loss term (default) or the paper's reward
    # "none": reasoning decisions earn no reward and lambda1 / lambda2 act as loss terms
    # (docs/architecture.md, section 2);
    # "paper": r_k = -lambda1 H - lambda2 ||dz||^2 as written, which pays the policy to avoid success (issue 9)
    reasoning_reward: str = "none"  # "none": lambda1 / lambda2 are loss terms; "paper": they are rewards r_k
    log_std_floor: float = -2.0  # per-dimension floor on log sigma_u: penalty below it (denoising stops there)
    log_std_floor_coef: float = 1.0  # weight of the log-std floor penalty
    # "mean": the action evaluation executes, exploring through u only (DPPO / ReinFlow); "sample":
    # chunks from the Gaussian head, whose sigma BC does not fit
    rollout_actions: str = "mean"  # rollout chunks: the action head's "mean" or a "sample" from its Gaussian
    # "sample": the action head's log sigma at the start of Stage 3 (None keeps the checkpoint's; BC never
    # fits it, and its initial -1, sigma 0.37 in normalised units, halves BC's success). With "mean" the
    # rollouts of one seed barely differ (u moves the action little), so grouped advantages see no contrast
    action_log_std: float | None = None
    # "sample": every u_k ~ pi_phi is a decision of its own (the paper's POMDP); "mean": u_k at pi_phi's mean, as
    # evaluation runs, so the sampled action chunk is the only decision and the reasoning trains through its
    # log-probability (u barely moves the action, issue 9, so sampled u adds K noisy decisions and little contrast)
    rollout_reasoning: str = "sample"
    minibatch_size: int = 64  # decision sequences (control steps) per minibatch
    epochs: int = 4  # passes over each rollout
    # a trust region on top of clipping (like SB3's target_kl, without its factor 1.5): an update stops at the
    # first minibatch whose approx KL to the rollout policy (the k3 estimator, averaged over ranks) exceeds
    # it, without taking that minibatch's step; None runs every epoch
    target_kl: float | None = None
    # standardise advantages per minibatch (CleanRL's --norm-adv). False keeps them in return units, as Dr.
    # GRPO does for group advantages: a group whose returns differ by little then trains by little, where
    # standardising scales a minibatch of near-equal returns up to the size of a success against a failure
    norm_adv: bool = True
    grad_clip: float = 1.0  # global grad-norm clip
    value_coef: float = 0.5  # weight of the critic's value loss
    critic_warmup_iterations: int = 2  # first iterations update the critic only (it starts fresh)
    # "grouped" (RIPT-VLA, SimpleVLA-RL): each episode's decisions get its return minus the mean of the
    # others' in its group; groups that all succeed or all fail carry no signal and are dropped
    advantage: str = "gae"  # "gae": the critic's GAE; "grouped": critic-free RLOO over groups of episodes
    group_size: int = 4  # "grouped": whole episodes per group, one task and seed
    # "grouped": the discount per env step of the episode returns a group compares. 1: success or not, so a
    # group that all succeeds is dropped; < 1: a success after L steps scores group_gamma^(L-1), so faster
    # successes beat slower ones and such groups train too
    group_gamma: float = 1.0
    # "grouped": a failed episode returns failure_credit x its best shaped reward / SHAPED_REWARD_MAX (10 in
    # Meta-World v3) instead of 0, so a near miss outranks a wide one and all-failure groups train too; it
    # must stay below the slowest success's return (success_reward x group_gamma^(max_episode_steps - 1)).
    # Pair it with norm_adv=False: standardised, the near-equal credits of an all-failed group whose
    # failures barely move the shaped reward train at full size (docs/results.md: -36 points on MT10 tasks)
    failure_credit: float = 0.0
    lambda_within_step: float = 1.0  # GAE lambda between reasoning iterations of one control step
    bootstrap_truncated: bool = True  # an episode cut by max_episode_steps bootstraps from V(last frame)
    shaped_reward: bool = False  # add the simulator's shaped reward (scaled) to the success reward
    shaped_scale: float = 0.01  # scale of the shaped reward when shaped_reward is on
    # "gae" only: add potential-based shaping F = gamma^n Phi(s') - Phi(s) with Phi = shaped reward /
    # SHAPED_REWARD_MAX and Phi = 0 once an episode succeeds (Ng, Harada & Russell 1999). Over an episode it
    # telescopes to gamma^L Phi(s_L) - Phi(s_0) (-Phi(s_0) for a success), so the best policy is the success-only
    # one, while each control step that moves towards the goal is credited at once. Unlike shaped_reward, it never
    # pays a policy to hover near the goal instead of succeeding (hovering earns (gamma^n - 1) Phi <= 0 a step)
    potential_shaping: bool = False
    success_reward: float = 1.0  # reward of the step that reaches success
    bc_coef: float = 0.0  # optional BC term on demonstrations against collapse
    # self-imitation (training/self_imitation.py, "grouped" only): after each PPO update, this many policy
    # optimiser steps of the BC loss on decisions of successful rollout episodes, labelled with the actions
    # the env executed (with the demonstrations' BC term beside it when bc_coef > 0); 0: off
    self_imitation_steps: int = 0
    self_imitation_capacity: int = 10_000  # decisions the success replay keeps (FIFO; ~25 kB each at 2 x 64 px)
    # the supervised terms' batches (bc_coef's demonstrations, the self-imitation replay) augmented as Stage 1's
    # are (bc.augment_shift, bc.paraphrase, bc.word_dropout); False: as stored
    augment: bool = False
    # EMA of the policy's weights over its optimiser steps, saved as the stage's policy (as Stages 1-2 do);
    # rollouts and updates use the raw weights. 0: off, the last iterate is saved
    ema_decay: float = 0.0
    # "ppo": the clipped likelihood-ratio update on rollouts (above). "branch": one policy-optimiser step per
    # iteration on antithetic branch rollouts of the evaluated (mean) policy (training/branch.py): pairs of
    # envs split once by +-branch_sigma x eps; no critic, no action noise; bc_coef's term rides along
    estimator: str = "ppo"
    branch_pairs: int = 48  # "branch": finished pairs per update (~11k env steps at the defaults on peg-insert)
    branch_sigma: float = 0.1  # "branch": the split chunk's offset, in normalised action units
    # "branch": chunks each branch runs, the split's included; 0 runs both to their episode's end (success or
    # max_episode_steps), so that the gap is the episode's return, not a window's
    branch_window: int = 10
    branch_max: int = 40  # "branch": a pair splits at a control step drawn from [1, branch_max)
    # "branch": "rank" weighs each pair's direction by its slope's sign x rank (the only form with measurable
    # signal, docs/results.md); "raw" by (R+ - R-) / (2 sigma)
    branch_slopes: str = "rank"
    # the modules Stage 3 updates (the critic always trains, the exit gate never): "all" (the paper's joint
    # fine-tuning), "action_head" alone, or "reasoning" (init, reasoning policy, transition: the latent
    # reasoning alone, the action head and encoder frozen). The branch estimate's signal sits in the action head
    # (docs/results.md), while an update of every weight moves the encoder by as much as the head
    trained: str = "all"
    # the policy optimiser: "adam" (CleanRL's, eps 1e-5) moves each weight by ~lr whatever its gradient's
    # size, noise included; "sgd" (momentum 0.9) moves it in proportion to its gradient
    optimizer: str = "adam"
    max_episode_steps: int = 500  # env step limit during rollouts (the evaluation protocol's horizon)
    log_every: int = 1  # iterations between log.jsonl lines
    ckpt_every: int = 5  # iterations between resumable checkpoints
    # iterations between policy snapshots kept for learning curves (0: none): <run>/ppo_snapshots/iter_NNNN,
    # weights only (with EMA on, the average), for `avavla curve` to evaluate against env steps
    snapshot_every: int = 0
    torch_threads: int = 1  # CPU intra-op threads during Stage 3 (0: torch's default); see ppo.run_ppo

    def __post_init__(self):
        if self.action_log_std is not None and not -7.0 <= self.action_log_std <= 1.0:
            raise ValueError(f"ppo.action_log_std={self.action_log_std}: expected None or a log sigma in [-7, 1]")
        if self.rollout_reasoning == "mean" and self.rollout_actions != "sample":
            raise ValueError(
                "ppo.rollout_reasoning=mean with rollout_actions=mean leaves no stochastic decision to train; "
                "add --set ppo.rollout_actions=sample"
            )
        if self.action_log_std is not None and self.rollout_actions != "sample":
            raise ValueError(
                f"ppo.action_log_std={self.action_log_std} sets the sigma of sampled actions, but "
                f"rollout_actions={self.rollout_actions!r} executes the mean; add --set ppo.rollout_actions=sample"
            )
        if not 0 < self.group_gamma <= 1:
            raise ValueError(f"ppo.group_gamma={self.group_gamma}: expected a discount in (0, 1]")
        slowest = self.success_reward * self.group_gamma ** (self.max_episode_steps - 1)
        if self.failure_credit and (self.advantage != "grouped" or not 0.0 < self.failure_credit < slowest):
            raise ValueError(
                f"ppo.failure_credit={self.failure_credit}: expected advantage='grouped' (got "
                f"{self.advantage!r}) and 0 < credit < {slowest:.3g}, the return of a success at the last of "
                f"max_episode_steps={self.max_episode_steps} (success_reward x group_gamma^(steps - 1)), so "
                f"that any success outranks any failure"
            )
        if self.potential_shaping and (self.advantage != "gae" or self.shaped_reward):
            raise ValueError(
                f"ppo.potential_shaping adds gamma^n Phi(s') - Phi(s) to the critic's per-step rewards: it needs "
                f"advantage='gae' (got {self.advantage!r}; in a group of one seed it shifts every return alike) and "
                f"shaped_reward=False (got {self.shaped_reward}; the raw shaped reward pays hovering near the goal)"
            )
        if self.failure_credit and self.shaped_reward:
            raise ValueError(
                "ppo.failure_credit scores failures by their best shaped reward; ppo.shaped_reward adds the shaped "
                "reward to every step's return as well: set one of them"
            )
        if self.snapshot_every < 0:
            raise ValueError(f"ppo.snapshot_every={self.snapshot_every}: expected 0 (no snapshots) or iterations >= 1")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ppo.ema_decay={self.ema_decay}: expected 0 (off) <= decay < 1")
        if self.self_imitation_steps < 0 or self.self_imitation_capacity < 1:
            raise ValueError(
                f"ppo.self_imitation_steps={self.self_imitation_steps}, ppo.self_imitation_capacity="
                f"{self.self_imitation_capacity}: expected steps >= 0 and capacity >= 1"
            )
        if self.self_imitation_steps and self.advantage != "grouped":
            raise ValueError(
                f"ppo.self_imitation_steps={self.self_imitation_steps} replays whole successful episodes, which "
                f"only grouped rollouts collect; add --set ppo.advantage=grouped or set it to 0"
            )
        if self.target_kl is not None and not self.target_kl > 0:
            raise ValueError(f"ppo.target_kl={self.target_kl}: expected None or a KL > 0")
        if self.advantage == "grouped" and (self.group_size < 2 or self.n_envs % self.group_size):
            raise ValueError(
                f"advantage='grouped' needs group_size >= 2 dividing n_envs; got group_size="
                f"{self.group_size}, n_envs={self.n_envs}"
            )
        if self.estimator == "branch" and (
            self.n_envs % 2 or self.branch_pairs < 1 or self.branch_sigma <= 0 or self.branch_window < 0
        ):
            raise ValueError(
                f"ppo.estimator='branch' needs an even n_envs (pairs), branch_pairs >= 1, branch_sigma > 0 and "
                f"branch_window >= 0 (0: to the episode's end); got n_envs={self.n_envs}, "
                f"branch_pairs={self.branch_pairs}, branch_sigma={self.branch_sigma}, "
                f"branch_window={self.branch_window}"
            )
        if self.estimator == "branch" and self.branch_max < 2:
            raise ValueError(f"ppo.branch_max={self.branch_max}: expected >= 2 (splits come at steps 1 .. max - 1)")
        if self.trained == "action_head" and self.estimator == "ppo" and self.rollout_actions == "mean":
            raise ValueError(
                "ppo.trained=action_head with rollout_actions=mean leaves PPO no decision that the action head "
                "takes (only the reasoning's u are sampled); add --set ppo.rollout_actions=sample, or use "
                "--set ppo.estimator=branch"
            )
        if self.estimator == "branch" and self.self_imitation_steps:
            raise ValueError("ppo.self_imitation_steps needs grouped PPO rollouts, not ppo.estimator='branch'")
        for name, options in (
            ("reasoning_reward", ("none", "paper")),
            ("rollout_actions", ("mean", "sample")),
            ("rollout_reasoning", ("mean", "sample")),
            ("advantage", ("gae", "grouped")),
            ("estimator", ("ppo", "branch")),
            ("branch_slopes", ("raw", "rank")),
            ("trained", tuple(TRAINED_MODULES)),
            ("optimizer", ("adam", "sgd")),
        ):
            if getattr(self, name) not in options:
                lookup(f"ppo.{name}", getattr(self, name), dict.fromkeys(options))


CALIBRATION_FRAMES = ("demos", "rollouts")


@dataclass
class CalibrateConfig:
    """Stage 4: exit-gate calibration (labels, BCE, tau sweep, risk-controlled tau)."""

    # "deviation" labels the event the risk test certifies (issue 9: the paper's look-ahead labels
    # disagreed with it on 29% of states)
    label_rule: str = "deviation"  # exit labels: "deviation" (within risk_epsilon of full depth) or "lookahead"
    lookahead: int = 3  # k: iterations of look-ahead that define "no further improvement"
    delta: float = 0.05  # a state is positive when going on improves quality by less than this
    quality: str = "action_error"  # "action_error" against demonstrations, or "value" (critic)
    steps: int = 300  # BCE optimiser steps
    batch_size: int = 64  # samples per BCE step and per traced batch
    lr: float = 1e-3  # Adam learning rate of the exit gate
    taus: tuple[float, ...] = (0.3, 0.4, 0.5, 0.55, 0.6, 0.7, 0.8, 0.9, 0.95, 0.98, 0.99)  # candidate thresholds
    # scores saturate near 1, where a fixed grid has no points (median 0.988 at depth 4, issue 9)
    score_quantiles: int = 64  # quantiles of the held-out gate scores added to the taus
    risk_epsilon: float = 0.1  # tolerated ||a_exit - a_full||_inf over the executed actions (normalised units)
    risk_delta: float = 0.1  # tolerated probability of exceeding epsilon
    risk_confidence: float = 0.05  # LTT error level of the binomial bound
    # held-out frames of one episode are correlated, so the risk test thins them
    risk_stride: int = 8  # the risk test keeps frames with frame_index % risk_stride == 0
    max_batches: int = 100  # batches for labels / the sweep, each of train and held-out (repeats are dropped)
    log_every: int = 25  # steps between log.jsonl lines
    # where the gate and the risk test see states: "demos" (held-out demonstration episodes) or
    # "rollouts" (the policy's own full-depth episodes in the suite's simulator; training/calibration_frames.py)
    frames: str = "demos"
    rollout_episodes: int = 16  # "rollouts": episodes per task (even ones train the gate, odd ones test the risk)
    rollout_n_envs: int = 4  # "rollouts": parallel env worker processes
    rollout_max_steps: int = 500  # "rollouts": episode limit (evaluation's on Meta-World)
    # before the gate: Adam steps that distil every depth's executed actions onto the starting policy's
    # full-depth ones on the gate's training frames (training/depth_distill.py; 0: off, the policy is kept)
    distill_steps: int = 0  # the most Adam steps; fewer when the full depth drifts (below)
    distill_lr: float = 1e-4  # its learning rate
    # the distillation stops, and returns to its last check within budget, once the full depth's executed
    # actions moved by more than risk_epsilon on a larger share than this of held-out frames (one in three
    # of each task's gate episodes, not distilled on), so an exit's action lies within 2 risk_epsilon of the
    # starting policy's except with probability about risk_delta + this (the share is an estimate, not a
    # bound); 1.0: never stop early (issue 9: 400 steps cost one RL policy 11 points at full depth, another 3)
    distill_max_drift: float = 0.05
    distill_check_every: int = 25  # steps between those checks
    # > 0: distil into a per-depth exit adapter of this hidden width (model/exit_adapter.py) instead of the
    # shared reasoning modules and action head, so the full depth cannot move (its drift is 0 by construction)
    distill_adapter: int = 0

    def __post_init__(self):
        if self.label_rule not in ("deviation", "lookahead"):
            lookup("label_rule", self.label_rule, dict.fromkeys(("deviation", "lookahead")))
        if self.frames not in CALIBRATION_FRAMES:
            lookup("calibrate.frames", self.frames, dict.fromkeys(CALIBRATION_FRAMES))
        if self.frames == "rollouts":
            if self.label_rule == "lookahead" and self.quality == "action_error":
                raise ValueError(
                    "calibrate.frames='rollouts' has no demonstration to score the look-ahead labels against: "
                    "use label_rule='deviation', or quality='value'"
                )
            if self.rollout_episodes < 2 or self.rollout_n_envs < 1 or self.rollout_max_steps < 1:
                raise ValueError(
                    f"need rollout_episodes >= 2 (one to train the gate, one to test), rollout_n_envs >= 1 and "
                    f"rollout_max_steps >= 1; got {self.rollout_episodes}, {self.rollout_n_envs}, "
                    f"{self.rollout_max_steps}"
                )
        if self.distill_steps < 0 or not self.distill_lr > 0:
            raise ValueError(f"need distill_steps >= 0 and distill_lr > 0, got {self.distill_steps}, {self.distill_lr}")
        if not 0.0 <= self.distill_max_drift <= 1.0 or self.distill_check_every < 1:
            raise ValueError(
                f"need 0 <= distill_max_drift <= 1 (a share of frames) and distill_check_every >= 1, got "
                f"{self.distill_max_drift}, {self.distill_check_every}"
            )
        if self.distill_adapter < 0 or (self.distill_adapter and not self.distill_steps):
            raise ValueError(
                f"calibrate.distill_adapter={self.distill_adapter}: need a hidden width >= 0, and > 0 only with "
                f"calibrate.distill_steps > 0 (the adapter is what the distillation trains; got {self.distill_steps})"
            )
        if self.risk_stride < 1 or self.score_quantiles < 0:
            raise ValueError(
                f"need risk_stride >= 1 and score_quantiles >= 0, got {self.risk_stride}, {self.score_quantiles}"
            )


@dataclass
class TrainConfig:
    """Everything a training run reads; saved as <out_dir>/train_config.json."""

    model: AVAConfig = field(default_factory=lambda: AVAConfig(action_head="gaussian"))  # the model
    data: DataConfig = field(default_factory=DataConfig)  # the demonstrations
    bc: SupervisedConfig = field(default_factory=SupervisedConfig)  # Stage 1: behaviour cloning
    warmup: SupervisedConfig = field(
        default_factory=lambda: SupervisedConfig(  # Stage 2: latent warmup
            steps=500, lr=1e-4, smoothness=0.1, u_mode="sample", lr_warmup_steps=50
        )
    )
    ppo: PPOConfig = field(default_factory=PPOConfig)  # Stage 3: PPO on task reward
    calibrate: CalibrateConfig = field(default_factory=CalibrateConfig)  # Stage 4: exit-gate calibration
    suite: str = "mt10"  # tasks for PPO rollouts and evaluation (a suite or a task name)
    out_dir: OutDir = "runs/default"  # run folder: one folder per stage, log.jsonl, split.json
    seed: int = 0  # base seed of initialisation, data order, the episode split and rollouts
    preset: str = "small"  # preset the defaults come from: small | paper | tiny

    # --- presets and overrides
    @classmethod
    def preset_config(cls, name: str = "small") -> TrainConfig:
        return lookup("training preset", name, TRAIN_PRESETS)()

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        """A full config (train_config.json) or a partial one: fields it names replace those of its
        "preset" (default "small"), so a recipe file lists only what differs (configs/mt10.json)."""
        if not isinstance(data, dict):
            raise ValueError(f"a training config must be a JSON object; got {type(data).__name__}")
        cfg = cls.preset_config(data.get("preset", "small"))
        model = data.get("model")
        if isinstance(model, dict) and "policy" in model:  # the CoT fields exist once the model is a CoTConfig
            cfg = cfg.with_policy(model["policy"])
        return cfg.override({k: v for k, v in _flatten(data).items()})

    def with_policy(self, name: str) -> TrainConfig:
        """The same run for policy `name` ("ava" or "cot"), on the same encoder and action head."""
        return dataclasses.replace(self, model=config_for_policy(self.model, name))

    @property
    def policy(self) -> str:
        return policy_name(self.model)

    def save(self, path: str | Path) -> None:
        atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> TrainConfig:
        return cls.from_dict(json.loads(Path(path).read_text()))

    def override(self, values: dict[str, object]) -> TrainConfig:
        """Replace dotted fields ("bc.steps": 100, "model.latent_dim": 64); returns a validated copy."""
        data = self.to_dict()
        for key, value in values.items():
            node, *path = key.split(".")
            target = data
            known = _flatten(self.to_dict())
            if key not in known:
                raise unknown_name_error("config field", key, known)
            for part in [node, *path][:-1]:
                target = target[part]
            target[key.split(".")[-1]] = _coerce(value, known[key], key)
        return _build(data)


def _flatten(d: dict, prefix: str = "") -> dict:
    """{"bc": {"steps": 5}} -> {"bc.steps": 5}: sections are the top level only, so a field whose value
    is a dict (data.rename_map) stays one field."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and not prefix:
            out.update(_flatten(v, f"{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _coerce(value, current, key: str):
    """`--set` values arrive as strings: parse them as JSON, keep strings that are not JSON."""
    if isinstance(value, str) and current is None:  # optional fields (paths): JSON if it parses, else the string
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    if isinstance(value, str) and not isinstance(current, str):
        try:
            value = json.loads(value)
        except json.JSONDecodeError as e:
            raise ValueError(f"--set {key}={value!r}: expected a value like {json.dumps(current)}") from e
    if isinstance(current, (list, tuple)) and isinstance(value, (list, tuple)):
        return list(value)
    if current is not None and value is not None and type(current) is float and isinstance(value, int):
        return float(value)
    if (
        current is not None
        and value is not None
        and type(value) is not type(current)
        and not (isinstance(current, (list, tuple)))
    ):
        raise ValueError(
            f"{key}={value!r} has type {type(value).__name__}; expected {type(current).__name__} like {current!r}"
        )
    return value


def _build(data: dict) -> TrainConfig:
    sections = {
        "model": config_class(data["model"]),
        "data": DataConfig,
        "bc": SupervisedConfig,
        "warmup": SupervisedConfig,
        "ppo": PPOConfig,
        "calibrate": CalibrateConfig,
    }
    kwargs = {
        k: (cls(**data[k]) if k != "calibrate" else cls(**{**data[k], "taus": tuple(data[k]["taus"])}))
        for k, cls in sections.items()
    }
    return TrainConfig(**kwargs, **{k: v for k, v in data.items() if k not in sections})


def _small() -> TrainConfig:
    # the Gaussian head: same BC loss as "l1", plus the log-std PPO samples with (Stage 3).
    # bc_coef=1: on MT10 (docs/results.md) 15 PPO iterations without the BC term fell from 47% to
    # 13% success (the smoothness/entropy terms dominate the sparse task reward); with it, 48%.
    return TrainConfig(model=AVAConfig.preset("small", action_head="gaussian"), ppo=PPOConfig(bc_coef=1.0))


def _paper() -> TrainConfig:
    """The appendix: BC 100K steps at batch 64, warmup 50K, the PPO table; depth as `small`'s (6; the paper's
    no-exit latency row runs 5.0 iterations)."""
    return TrainConfig(
        model=AVAConfig.preset("paper", action_head="gaussian"),
        bc=SupervisedConfig(steps=100_000, batch_size=64, lr=1e-4, lr_warmup_steps=2000, ckpt_every=5000),
        warmup=SupervisedConfig(
            steps=50_000, batch_size=64, lr=1e-4, smoothness=0.1, u_mode="sample", lr_warmup_steps=1000, ckpt_every=5000
        ),
        ppo=PPOConfig(
            iterations=2400,
            n_envs=8,
            rollout_steps=64,
            minibatch_size=64,
            epochs=4,
            lr_policy=3e-5,
            lr_critic=1e-4,
            clip=0.2,
            gae_lambda=0.95,
            entropy_coef=0.01,
            smoothness_coef=0.1,
            grad_clip=1.0,
            max_episode_steps=500,
        ),
        preset="paper",
    )


def _tiny() -> TrainConfig:
    return TrainConfig(
        model=AVAConfig.preset("tiny", image_size=64, cnn_channels=(8, 16, 16), action_head="gaussian"),
        bc=SupervisedConfig(steps=6, batch_size=8, lr_warmup_steps=2, log_every=2, ckpt_every=3),
        warmup=SupervisedConfig(
            steps=4, batch_size=8, lr_warmup_steps=1, smoothness=0.1, u_mode="sample", log_every=2, ckpt_every=2
        ),
        ppo=PPOConfig(
            iterations=2,
            n_envs=2,
            rollout_steps=8,
            reasoning_steps=2,
            minibatch_size=4,
            epochs=2,
            max_episode_steps=20,
            ckpt_every=1,
            critic_warmup_iterations=0,
        ),
        calibrate=CalibrateConfig(steps=10, batch_size=8, max_batches=2, log_every=5),
        suite="reach-v3",
        preset="tiny",
    )


TRAIN_PRESETS = {"small": _small, "paper": _paper, "tiny": _tiny}
