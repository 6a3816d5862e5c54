"""How far a policy's actions are from the scripted expert's at the states the policy itself visits.

Closed-loop failure that held-out action error does not show (covariate shift, a policy that copies
its own trajectory) appears here: the policy runs its episodes, and at every step the task's
Meta-World expert is asked what it would do in that state (it reads the privileged 39-d state; the
policy does not). The gap is reported by distance from the gripper to the expert's current target.

    python scripts/expert_gap.py runs/NAME/bc/policy --task reach-v3 --episodes 8

Episode seeds are the evaluation seeds (10,000 + i), as `avavla eval` uses them.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
import torch

from avavla.data.expert import expert_target, make_expert
from avavla.envs.metaworld_env import MetaWorldEnv
from avavla.envs.seeding import EVAL_SEED_OFFSET
from avavla.policy import AVAPolicy

BINS = ((0.0, 0.05), (0.05, 0.1), (0.1, 0.2), (0.2, np.inf))  # gripper-to-target distance, m


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("policy", help="checkpoint folder (runs/NAME/STAGE/policy)")
    p.add_argument("--task", default="reach-v3")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--max-steps", type=int, default=300)
    p.add_argument("--fixed-depth", type=int, default=None, help="reasoning iterations (default: the gate)")
    a = p.parse_args()

    policy = AVAPolicy.from_pretrained(a.policy).eval()
    if a.fixed_depth:
        policy.set_exit(tau=2.0, max_steps=a.fixed_depth)  # a score never reaches 2: always the full depth
    c = policy.config
    env = MetaWorldEnv(task=a.task, cameras=tuple(c.cameras), image_size=c.image_size, max_steps=a.max_steps)
    expert = make_expert(a.task)
    gaps: dict[tuple, list] = {b: [] for b in BINS}
    for i in range(a.episodes):
        obs, info = env.reset(seed=EVAL_SEED_OFFSET + i)
        policy.reset()
        distances = []
        for _ in range(a.max_steps):
            full = info["privileged"]["full_state"]
            with warnings.catch_warnings():  # the experts warn about their own gains every step
                warnings.simplefilter("ignore")
                wanted = np.clip(expert.get_action(full), -1.0, 1.0)
                target = expert_target(expert, full)
            batch = {k: torch.from_numpy(np.ascontiguousarray(v))[None] for k, v in obs.items()}
            batch["task"] = [info["task"]]
            with torch.inference_mode():
                action = policy.select_action(batch)[0].numpy()
            d = float(np.linalg.norm(env.unwrapped._mw.tcp_center - target))
            distances.append(d)
            for lo, hi in BINS:
                if lo <= d < hi:
                    gaps[(lo, hi)].append(np.abs(action[:3] - wanted[:3]))
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        dist = np.asarray(distances)
        print(
            f"seed {EVAL_SEED_OFFSET + i}: success {bool(info['success'])}, {len(distances)} steps, "
            f"target distance min {dist.min():.3f} / final {dist[-1]:.3f} m"
        )
    print("gripper-to-target distance (m) | steps | mean |policy - expert| action, x y z")
    for (lo, hi), g in gaps.items():
        if g:
            print(f"{lo:.2f}-{hi:.2f} | {len(g)} | " + " ".join(f"{v:.3f}" for v in np.mean(g, 0)))
    env.close()


if __name__ == "__main__":
    main()
