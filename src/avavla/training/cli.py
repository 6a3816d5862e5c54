"""`avavla train`: run one stage or all four; every config field is a flag (tyro), with its default and doc.

    avavla train --stage all --config configs/mt10.json           # a config file by path
    avavla train --preset tiny --bc.steps 200 --model.cameras corner2 --out runs/t
    avavla train --set bc.steps=200 --set 'model.cameras=["corner2"]'  # the compact form: JSON values
    avavla train --config configs/mt10.json --print-config        # the resolved config (train_config.json)
    avavla train --policy cot --config configs/mt10.json --out runs/mt10_cot  # the explicit-CoT baseline (BC)
    avavla train --stage ppo --out runs/mt10 --resume             # continue after a kill (runs/mt10's own config)
    torchrun --nproc-per-node 2 -m avavla.cli train --stage bc    # DDP (gloo on CPU, nccl on CUDA)

The defaults `--help` shows are those of --config, --preset, --policy and --set, which are read
first; the field flags apply on top of them. With --resume and no --config, the run folder's own
train_config.json is the config (when it has one), so a resumed run continues what it was training.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from avavla.training.config import TrainConfig
from avavla.training.pipeline import resolve_stages, train

Flag = Annotated[bool, tyro.conf.FlagCreatePairsOff]  # --resume alone, no --no-resume


@dataclass
class TrainCommand:
    """Train AVA-VLA: BC -> latent warmup -> PPO -> exit-gate calibration (or the CoT baseline's BC)."""

    cfg: Annotated[TrainConfig, tyro.conf.arg(name="")] = field(default_factory=TrainConfig)
    stage: str = "all"  # bc | warmup | ppo | calibrate | all, or a comma list
    config: str | None = None  # a JSON config file (configs/mt10.json, a run's train_config.json) over its preset
    policy: str | None = None  # ava (AVA-VLA, the default) | cot (the explicit chain-of-thought baseline, stage bc)
    set: Annotated[tuple[str, ...], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="KEY=VALUE")] = ()
    """compact override, repeatable: --set bc.steps=200 --set 'model.cameras=["corner2"]' (JSON values)"""
    resume: Flag = False  # continue the stages' checkpoints in --out
    print_config: Flag = False  # print the resolved config as JSON (what train_config.json will hold) and exit
    progress: bool = True  # progress bars
    tensorboard: Flag = False  # mirror log.jsonl to TensorBoard (pip install 'avavla[tensorboard]')
    wandb: str | None = None  # mirror log.jsonl to this Weights & Biases project (pip install 'avavla[wandb]')


def parse_sets(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set {item!r}: expected key=value, e.g. --set bc.steps=200")
        out[key.strip()] = value
    return out


def base_config(config: str | None, preset: str | None, policy: str | None, sets: list[str]) -> TrainConfig:
    """The config the field flags apply to: a file over its preset (or --preset), or a preset; then --set."""
    if config:
        try:
            data = json.loads(Path(config).read_text())
        except OSError as e:
            raise ValueError(f"--config {config}: {e.strerror}") from None
        named = data.get("preset") if isinstance(data, dict) else None
        if preset and named and preset != named:
            raise ValueError(f"--preset {preset} but {config} names preset {named!r}; drop one of them")
        cfg = TrainConfig.from_dict({"preset": preset or "small", **data} if isinstance(data, dict) else data)
    else:
        cfg = TrainConfig.preset_config(preset or "small")
    if policy:
        cfg = cfg.with_policy(policy)
    return cfg.override(parse_sets(sets))


def resumed_config(out: str | None) -> str | None:
    """A run folder's train_config.json, which --resume without --config continues; None if there is none."""
    if not out or not (path := Path(out) / "train_config.json").is_file():
        return None
    print(f"avavla train: resuming {out} with its own config {path} (--config FILE to use another)", file=sys.stderr)
    return str(path)


def parse_command(argv: list[str]) -> TrainCommand:
    """argv -> the command, its config resolved (tyro's own errors exit 2, with the nearest flag names)."""
    first = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    for name in ("--config", "--preset", "--policy"):
        first.add_argument(name)
    first.add_argument("--set", action="append", default=[])
    first.add_argument("--out", "--out-dir", dest="out")
    first.add_argument("--resume", action="store_true")
    known, _ = first.parse_known_args(argv)
    config = known.config or resumed_config(known.out if known.resume else None)
    base = base_config(config, known.preset, known.policy, known.set)
    first_line, *_, precedence = __doc__.strip().split("\n\n")
    return tyro.cli(
        TrainCommand,
        args=argv,
        default=TrainCommand(cfg=base),
        prog="avavla train",
        description=f"{first_line}\n\n{precedence}",
    )


def cli_main(argv: list[str]) -> int:
    try:
        cmd = parse_command(argv)
    except ValueError as e:
        raise SystemExit(f"avavla train: {e}") from None
    if cmd.print_config:
        print(json.dumps(cmd.cfg.to_dict(), indent=2))
        return 0
    try:
        stages = resolve_stages(cmd.stage, cmd.cfg.policy)
        results = train(
            cmd.cfg,
            stages,
            resume=cmd.resume,
            show_progress=cmd.progress,
            tensorboard=cmd.tensorboard,
            wandb_project=cmd.wandb,
        )
    except ValueError as e:
        raise SystemExit(f"avavla train: {e}") from None
    print(
        json.dumps(
            {k: {m: v for m, v in r.items() if isinstance(v, (int, float, str))} for k, r in results.items()}, indent=2
        )
    )
    print(f"reproduce: avavla train {shlex.join(argv)}")
    return 0
