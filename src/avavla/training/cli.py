"""`avavla train`: run one stage or all four, with presets, a config file and --set overrides.

    avavla train --stage all --set data.root=data/mt10 --out runs/mt10
    avavla train --policy cot --set data.root=data/mt10 --out runs/mt10_cot   # the explicit-CoT baseline (BC)
    avavla train --stage ppo --out runs/mt10 --resume            # continue after a kill
    torchrun --nproc-per-node 2 -m avavla.cli train --stage bc  # DDP (gloo on CPU, nccl on CUDA)
"""

from __future__ import annotations

import argparse
import json
import shlex

from avavla.training.config import TrainConfig
from avavla.training.pipeline import resolve_stages, train


def parse_sets(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set {item!r}: expected key=value, e.g. --set bc.steps=200")
        out[key.strip()] = value
    return out


def build_config(args) -> TrainConfig:
    cfg = TrainConfig.load(args.config) if args.config else TrainConfig.preset_config(args.preset)
    if args.policy:
        cfg = cfg.with_policy(args.policy)
    sets = parse_sets(args.set)
    if args.out:
        sets["out_dir"] = args.out
    return cfg.override(sets)


def cli_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="avavla train", description=__doc__.split("\n")[0])
    ap.add_argument("--stage", default="all", help="bc | warmup | ppo | calibrate | all (or a comma list)")
    ap.add_argument("--preset", default="small", help="training preset: small | paper | tiny")
    ap.add_argument("--policy", help="ava (AVA-VLA, the default) | cot (explicit chain-of-thought baseline, stage bc)")
    ap.add_argument("--config", help="a JSON file written by a previous run (train_config.json)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override, e.g. bc.steps=200")
    ap.add_argument("--out", help="run folder (same as --set out_dir=...)")
    ap.add_argument("--resume", action="store_true", help="continue the stages' checkpoints in --out")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--tensorboard", action="store_true", help="mirror the log to TensorBoard")
    ap.add_argument("--wandb", metavar="PROJECT", help="mirror the log to Weights & Biases")
    args = ap.parse_args(argv)
    try:
        cfg = build_config(args)
        stages = resolve_stages(args.stage, cfg.policy)
        results = train(cfg, stages, resume=args.resume, show_progress=not args.no_progress,
                        tensorboard=args.tensorboard, wandb_project=args.wandb)
    except ValueError as e:
        raise SystemExit(f"avavla train: {e}") from None
    print(json.dumps({k: {m: v for m, v in r.items() if isinstance(v, (int, float, str))} for k, r in results.items()},
                     indent=2))
    print(f"reproduce: avavla train {shlex.join(argv)}")
    return 0
