"""The measurements experiments are made of, each a cache cell: evaluations, latency, latent traces.

- `evaluation_cell`: `avavla.evaluation.evaluate` of one row on held-out episode seeds; the cell folder
  holds its eval_info.json (lerobot's schema), which `avavla compare` and pairing read.
- `bench_cell`: `avavla bench latency`'s batch-1 table (bench_batch1) on the full model and the CoT baseline.
- `frame_latency_cell`: batch-1 latency of a row on held-out dataset frames, so that the exit gate
  decides on real observations (the bench feeds one fake observation); `frame_latency_cells`: the same
  for rows that a table compares, their calls interleaved frame by frame.
- `latent_trace`: z_0..z_K of every frame of a split with its labels (probes, distances, exit depths).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from avavla.experiments.variants import Row

LABEL_KEYS = ("label.ee_pos", "label.gripper_closed", "label.progress", "label.phase", "episode_index", "frame_index")


# ---------------------------------------------------------------------------- evaluation
def evaluation_cell(ctx, row: Row, seed: int, suite, perturbations: tuple, n_envs: int) -> dict:
    from avavla.envs.perturbations import cache_key

    ckpt = ctx.checkpoint(row.recipe, seed, suite)
    scale = ctx.scale
    key = {
        "checkpoint": ckpt.key,
        "row": row.settings(),
        "suite": suite.suite,
        "seed": seed,
        "episodes_per_task": scale.eval_episodes,
        "max_steps": scale.eval_max_steps,
        "perturbations": [cache_key(*p) for p in perturbations],
        "n_envs": n_envs,
    }

    def compute(folder: Path) -> dict:
        from avavla.envs import EnvConfig
        from avavla.envs.perturbations import PerturbationSpec
        from avavla.evaluation import evaluate

        policy = ctx.load(row, seed, suite)
        env_cfg = EnvConfig(
            image_size=policy.config.image_size,
            cameras=policy.config.cameras,
            perturbations=tuple(PerturbationSpec(name, float(sev)) for name, sev in perturbations),
        )
        info = evaluate(
            policy,
            suite.suite,
            scale.eval_episodes,
            seed=seed,
            n_envs=min(n_envs, scale.eval_episodes),
            max_steps=scale.eval_max_steps,
            out_dir=folder,
            env_cfg=env_cfg,
            async_=scale.async_envs,
            progress=ctx.progress,
        )
        return eval_summary(info)

    return ctx.cell("eval", key, compute)


def eval_summary(info: dict) -> dict:
    """The figures of an eval_info.json that tables use (the per-episode lists stay in the file)."""
    from avavla.evaluation import task_metrics

    overall, ava = info["overall"], info.get("ava") or {}
    return {
        k: overall[k]
        for k in ("pc_success", "n_episodes", "n_success", "pc_success_ci95", "pc_success_group_mean", "eval_s")
    } | {
        "per_group": {g: r["pc_success"] for g, r in info["per_group"].items()},
        "per_task": {t: m["pc_success"] for t, m in task_metrics(info).items()},
        "mean_reasoning_steps": ava.get("mean_reasoning_steps"),
        "reasoning_unit": ava.get("reasoning_unit"),
        "eval_latency_ms": (ava.get("latency_ms") or {}).get("mean"),
    }


# ---------------------------------------------------------------------------- latency
def bench_cell(ctx, seed: int, cot_tokens: int, cot_budget_ms: float) -> dict:
    """bench_batch1 on the full model (trained gate) and the trained CoT baseline, with a K_max row. The CoT
    rows write `cot_tokens` (what its evaluation wrote per step: on the bench's fake observation the decoder
    may never write <eos> and would run to its token limit); cot_matched gets `cot_budget_ms` per call."""
    full, cot = ctx.checkpoint("full", seed), ctx.checkpoint("cot", seed)
    key = {
        "checkpoint": full.key,
        "cot": cot.key,
        "n": ctx.scale.latency_calls,
        "warmup": ctx.scale.latency_warmup,
        "cot_tokens": int(cot_tokens),
        "cot_budget_ms": float(cot_budget_ms),
    }

    def compute(folder: Path) -> dict:
        import torch

        from avavla.bench.latency import bench_batch1
        from avavla.policy import AVAPolicy, CoTPolicy
        from avavla.utils.threads import torch_threads

        policy = AVAPolicy.from_pretrained(full.policy).eval()
        depths = tuple(sorted({3, 5, policy.config.max_steps, 10}))
        torch.manual_seed(0)
        with torch_threads(1):  # one intra-op thread, as policy inference runs beside env workers
            res = bench_batch1(
                policy,
                ctx.scale.latency_calls,
                ctx.scale.latency_warmup,
                adaptive_depth=2,
                trained_gate=True,
                cot=CoTPolicy.from_pretrained(cot.policy).eval(),
                cot_tokens=int(cot_tokens),
                depths=depths,
                cot_budget_ms=float(cot_budget_ms),
            )
        rows = res["rows"]
        rows["no_exit"] = rows[f"fixed_{policy.config.max_steps}"]
        return {
            "rows": rows,
            "cot": res["cot"],
            "iteration_ms": res["iteration_ms"],
            "max_steps": policy.config.max_steps,
            "exit_source": res["exit_source"],
        }

    return ctx.cell("bench", key, compute)


def frame_latency_cell(ctx, row: Row, seed: int) -> dict:
    """Mean / P90 latency (ms) and Hz of `row` at batch 1 over held-out frames, with its reasoning steps."""
    return frame_latency_cells(ctx, [row], seed)[row.key]


def frame_latency_cells(ctx, rows: list[Row], seed: int) -> dict[str, dict]:
    """frame_latency_cell's figures for every row at once, on the same held-out frames with the rows' calls
    interleaved frame by frame (in an order that rotates), so that drift in the machine's speed falls on every
    row alike, as `avavla bench latency` does; rows timed one after another read that drift as differences."""
    ckpts = {r.key: ctx.checkpoint(r.recipe, seed) for r in rows}
    key = {
        "rows": {r.key: {"checkpoint": ckpts[r.key].key, "row": r.settings()} for r in rows},
        "frames": ctx.scale.latency_calls,
        "warmup": ctx.scale.latency_warmup,
        "interleaved": 1,
    }

    def compute(folder: Path) -> dict:
        policies = {r.key: ctx.load(r, seed) for r in rows}
        loaded: dict[tuple, list] = {}
        batches = {}
        for r in rows:
            cfg = policies[r.key].config
            source = (str(ckpts[r.key].run), tuple(cfg.cameras), cfg.image_size)
            if source not in loaded:
                loaded[source] = list(
                    frame_loader(ctx, ckpts[r.key], "val", cfg, batch_size=1, limit=ctx.scale.latency_calls)
                )
            batches[r.key] = loaded[source]
        return {"rows": _timed_calls(policies, batches, ctx.scale.latency_warmup)}

    return ctx.cell("frame_latency_interleaved", key, compute)["rows"]


def _timed_calls(policies: dict, batches: dict[str, list], warmup: int) -> dict[str, dict]:
    """Batch-1 predict_action_chunk calls of every policy on its frames, frame by frame with the policies in a
    rotating order, one torch thread; warmup calls (the first frames again) are not timed."""
    import torch

    from avavla.utils.threads import torch_threads

    names = list(policies)
    n = min(len(b) for b in batches.values())
    times: dict[str, list] = {k: [] for k in names}
    steps: dict[str, list] = {k: [] for k in names}
    warmup = min(warmup, n)  # the first frames again, untimed
    with torch_threads(1):
        for i in range(warmup + n):
            frame = i - warmup if i >= warmup else i
            for name in names[i % len(names) :] + names[: i % len(names)]:
                policy = policies[name]
                policy.reset()
                t0 = time.perf_counter()
                policy.predict_action_chunk(batches[name][frame])
                if policy.device.type == "cuda":
                    torch.cuda.synchronize()
                if i >= warmup:
                    times[name].append(1e3 * (time.perf_counter() - t0))
                    steps[name].append(int(policy.last_info["reasoning_steps"][0]))
    out = {}
    for name in names:
        t = np.asarray(times[name])
        p50, p90 = np.percentile(t, [50, 90])
        out[name] = {
            "mean_ms": float(t.mean()),
            "p50_ms": float(p50),
            "p90_ms": float(p90),
            "hz": float(1e3 / t.mean()),
            "mean_steps": float(np.mean(steps[name])),
            "n_frames": len(t),
        }
    return out


# ---------------------------------------------------------------------------- latent traces
def episode_split(ckpt, cfg) -> dict[str, list[int]]:
    """The run's train / held-out episodes: its split.json when training stored one, else the same rule."""
    import json

    path = ckpt.run / "split.json"
    if path.exists():
        split = json.loads(path.read_text())
        return {"train": list(split["train"]), "val": list(split["val"])}
    from avavla.data import split_episodes

    train, val = split_episodes(cfg.data.root, cfg.data.val_fraction, seed=cfg.seed)
    return {"train": list(train), "val": list(val)}


def frame_loader(ctx, ckpt, split: str, model_cfg, batch_size: int = 64, limit: int | None = None):
    """Batches of the run's `split` frames ("train" or "val") in episode order, at most `limit` frames."""
    import torch

    from avavla.data import DemoDataset
    from avavla.training.config import TrainConfig

    cfg = TrainConfig.load(ckpt.run / "train_config.json")
    episodes = episode_split(ckpt, cfg)[split]
    if not episodes:
        raise ValueError(f"{ckpt.run}: no {split} episodes (data.val_fraction={cfg.data.val_fraction})")
    ds = DemoDataset(
        cfg.data.root,
        episodes=episodes,
        chunk_size=model_cfg.chunk_size,
        cameras=list(model_cfg.cameras),
        image_size=model_cfg.image_size,
        state_dim=model_cfg.state_dim,
        action_dim=model_cfg.action_dim,
    )
    n = len(ds) if limit is None else min(limit, len(ds))
    # evenly spaced frames when limited, so that every held-out episode is represented
    idx = np.unique(np.linspace(0, len(ds) - 1, n).round().astype(int))
    return torch.utils.data.DataLoader(torch.utils.data.Subset(ds, idx.tolist()), batch_size=batch_size, shuffle=False)


def latent_trace(ctx, recipe: str, seed: int, split: str) -> dict[str, np.ndarray]:
    """{"z": (N, K+1, Dz) z_0..z_K with mean u, "scores": (N, K) gate after each iteration, "exit_depth": (N,),
    labels (N, ...)} for up to scale.frames frames of `split`; K = the checkpoint's max_steps."""
    import torch

    from avavla.policy import AVAPolicy
    from avavla.policy.inputs import check_observation
    from avavla.training.calibrate import exit_depths, gate_scores

    ckpt = ctx.checkpoint(recipe, seed)
    policy = AVAPolicy.from_pretrained(ckpt.policy).eval()
    out: dict[str, list] = {"z": [], **{k: [] for k in LABEL_KEYS}}
    with torch.inference_mode():
        for batch in frame_loader(ctx, ckpt, split, policy.config, limit=ctx.scale.frames):
            obs = check_observation(batch, policy.config, batched=True)
            context = policy.encode(obs, carried=False)
            z0, steps = policy.model.unroll(context, policy.max_steps, u_mode="mean")
            out["z"].append(torch.stack([z0] + [s.z for s in steps], dim=1).float().cpu())  # (B, K+1, Dz)
            for k in LABEL_KEYS:
                out[k].append(torch.as_tensor(batch[k]))
        z = torch.cat(out["z"])
        scores = gate_scores(policy.model.exit_gate, z[:, 1:])  # (N, K)
        depth = exit_depths(scores, policy.tau, policy.min_steps)
    trace = {k: torch.cat(v).numpy() for k, v in out.items()}
    return trace | {"scores": scores.cpu().numpy(), "exit_depth": depth.cpu().numpy(), "tau": policy.tau}
