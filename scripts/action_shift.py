"""How far did training move a policy's mean actions, and is the move the same on every frame? (issue 9)

Compares two policies' executed mean chunks (mean reasoning at full depth, normalised action units) on the same
held-out demonstration frames of one task: the mean shift per action dimension, its mean size, and its spread
across frames (a spread well under the mean size says the move is a constant offset, not a per-state change).

    python scripts/action_shift.py runs/s0/warmup/policy runs/peg-branch/ppo/policy --task peg [--late-from 160]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from avavla.data.dataset import DemoDataset
from avavla.policy import AVAPolicy
from avavla.training.ppo_rollout import sample_step


def held_out_frames(data: str, split: Path, cameras, task: str, n: int, seed: int) -> tuple[dict, torch.Tensor]:
    """n random frames of the split's validation episodes whose instruction contains task, as one batch, and
    (n,) each frame's env step in its episode."""
    val = json.loads(split.read_text())["val"]
    ds = DemoDataset(data, chunk_size=1, cameras=cameras, episodes=val)
    rows, steps = [], []
    for i in np.random.default_rng(seed).permutation(len(ds)):
        item = ds[int(i)]
        if task.lower() in item["task"].lower():
            rows.append(item)
            steps.append(int(i) - int(ds.start[int(i)]))
        if len(rows) == n:
            break
    if not rows:
        raise SystemExit(f"--task {task!r}: no validation frame's instruction contains it")
    obs = {k: torch.stack([torch.as_tensor(r[k]) for r in rows]) for k in rows[0] if k.startswith("observation.")}
    obs["task"] = [r["task"] for r in rows]
    return obs, torch.tensor(steps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("before", help="policy folder (e.g. the warmup policy)")
    ap.add_argument("after", help="policy folder trained from it")
    ap.add_argument("--task", required=True, help="a word of the task's instruction, e.g. peg")
    ap.add_argument("--data", default="data/mt10_dart0.3")
    ap.add_argument("--split", default="runs/s0/split.json", help="the run's split.json (its val episodes are used)")
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--late-from", type=int, default=None, help="also report the shift on frames before and from this env step"
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    chunks = {}
    for name in ("before", "after"):
        policy = AVAPolicy.from_pretrained(getattr(args, name)).eval()
        if name == "before":
            obs, step = held_out_frames(
                args.data, Path(args.split), policy.config.cameras, args.task, args.frames, args.seed
            )
        chunks[name] = sample_step(policy, obs, policy.max_steps, "mean", "mean").action[
            :, : policy.config.n_action_steps
        ]
    shift = chunks["after"] - chunks["before"]  # (B, E, A)
    out = {
        "frames": len(shift),
        "mean_shift": shift.mean((0, 1)).tolist(),  # per action dimension
        "mean_abs_shift": shift.abs().mean((0, 1)).tolist(),
        "shift_std_across_frames": shift.mean(1).std(0).tolist(),
        "before_mean_abs_action": chunks["before"].abs().mean((0, 1)).tolist(),
    }
    if args.late_from is not None:  # does the move reach states a branch estimate never split at?
        for name, rows in (("early", step < args.late_from), ("late", step >= args.late_from)):
            out[f"{name}_frames"] = int(rows.sum())
            if rows.any():
                out[f"{name}_mean_shift"] = shift[rows].mean((0, 1)).tolist()
    print(json.dumps({k: np.round(v, 3).tolist() if isinstance(v, list) else v for k, v in out.items()}, indent=2))


if __name__ == "__main__":
    main()
