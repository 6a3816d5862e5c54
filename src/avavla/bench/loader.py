"""`avavla bench loader`: is training data-bound? Loader samples/s next to a training step's samples/s.

    avavla bench loader --root data/mt10 [--batch-size 64] [--num-workers 0,2] [--json out.json]

Rows: dataset construction (decode everything into memory), DataLoader throughput per
num_workers (shuffled, batches of --batch-size, worker start-up excluded and reported apart),
and one training step of `AVAPolicy(AVAConfig.preset(--preset))` (forward + backward + Adam) on
a batch from the same loader. Training is data-bound when the loader row is not well above the
step row. If the policy cannot be built, a small CNN+MLP step stands in and the output says so.
"""

from __future__ import annotations

import argparse
import json
import platform
import shlex
import time

import torch

from avavla.data import DemoDataset, load_stats
from avavla.data.features import image_key


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="avavla bench loader", description=__doc__.split("\n\n")[0])
    p.add_argument("--root", required=True, help="LeRobot v3 dataset folder")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--num-workers", default="0,2", help="comma-separated DataLoader num_workers to measure")
    p.add_argument("--batches", type=int, default=50, help="batches timed per loader setting")
    p.add_argument("--train-steps", type=int, default=10, help="optimiser steps timed (after 2 warm-up steps)")
    p.add_argument("--preset", default="small", help="AVAConfig preset of the training step")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's choice)")
    p.add_argument("--cache-dir", default=None, help="DemoDataset cache of decoded images (init time cold, then warm)")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    return p.parse_args(argv)


def time_loader(ds: DemoDataset, batch_size: int, num_workers: int, batches: int) -> dict:
    """Samples/s of a shuffled DataLoader; the first batch (worker start-up) is timed apart."""
    loader = torch.utils.data.DataLoader(
        ds, batch_size=batch_size, shuffle=True, num_workers=num_workers, drop_last=True, persistent_workers=False
    )
    t0 = time.perf_counter()
    it = iter(loader)
    next(it)
    first = time.perf_counter() - t0
    n, t1 = 0, time.perf_counter()
    for _ in range(batches):
        try:
            next(it)
        except StopIteration:  # small datasets: start another epoch
            it = iter(loader)
            next(it)
        n += batch_size
    seconds = time.perf_counter() - t1
    return {"num_workers": num_workers, "samples_per_s": n / seconds, "first_batch_s": first, "batches": batches}


def build_policy_step(ds: DemoDataset, root: str, preset: str):
    """(name, step(batch) -> None) for the lead's AVAPolicy, or a CNN+MLP stand-in if it won't build."""
    try:
        from avavla.config import AVAConfig
        from avavla.policy import AVAPolicy

        h, _ = ds.arrays[image_key(ds.cameras[0])].shape[1:3]
        cfg = AVAConfig.preset(preset, cameras=tuple(ds.cameras), image_size=int(h), chunk_size=ds.chunk_size)
        model = AVAPolicy(cfg, stats=load_stats(root))
        name = f"AVAPolicy(preset={preset!r})"

        def loss_of(batch):
            return model.forward(batch)[0]
    except Exception as err:  # noqa: BLE001 - any failure means: measure the stand-in and say why
        print(f"note: AVAPolicy unavailable ({type(err).__name__}: {err}); timing a small CNN+MLP step instead")
        model = _StandIn(ds)
        name = "stand-in CNN+MLP (AVAPolicy unavailable)"

        def loss_of(batch):
            return model.loss(batch)

    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    def step(batch) -> None:
        opt.zero_grad(set_to_none=True)
        loss_of(batch).backward()
        opt.step()

    return name, step


class _StandIn(torch.nn.Module):
    """4 conv layers + MLP regressing the action chunk (the reference step of docs/architecture.md, "Machine facts")."""

    def __init__(self, ds: DemoDataset):
        super().__init__()
        self.keys = [image_key(c) for c in ds.cameras]
        chans = [3 * len(self.keys), 32, 64, 64, 128]
        convs = [m for a, b in zip(chans, chans[1:]) for m in (torch.nn.Conv2d(a, b, 3, 2, 1), torch.nn.ReLU())]
        self.cnn = torch.nn.Sequential(*convs, torch.nn.AdaptiveAvgPool2d(1), torch.nn.Flatten())
        self.head = torch.nn.Sequential(
            torch.nn.Linear(128 + 4, 256), torch.nn.ReLU(), torch.nn.Linear(256, ds.chunk_size * 4)
        )

    def loss(self, batch: dict) -> torch.Tensor:
        img = torch.cat([batch[k] for k in self.keys], -1).permute(0, 3, 1, 2).float() / 255.0  # (B, 3C, H, W)
        pred = self.head(torch.cat([self.cnn(img), batch["observation.state"]], -1)).view_as(batch["action"])
        return ((pred - batch["action"]) ** 2)[~batch["action_is_pad"]].mean()


def time_train_step(step, batch: dict, steps: int) -> dict:
    for _ in range(2):
        step(batch)
    t0 = time.perf_counter()
    for _ in range(steps):
        step(batch)
    seconds = (time.perf_counter() - t0) / steps
    return {"ms_per_step": 1e3 * seconds, "samples_per_s": len(batch["task"]) / seconds}


def run(args: argparse.Namespace) -> dict:
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    ds = DemoDataset(args.root, cache_dir=args.cache_dir)
    init_s = time.perf_counter() - t0
    warm_init_s = None
    if args.cache_dir:
        t0 = time.perf_counter()
        ds = DemoDataset(args.root, cache_dir=args.cache_dir)
        warm_init_s = time.perf_counter() - t0
    loaders = [time_loader(ds, args.batch_size, int(w), args.batches) for w in args.num_workers.split(",") if w != ""]
    name, step = build_policy_step(ds, args.root, args.preset)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=args.batch_size, shuffle=True)))
    train = time_train_step(step, batch, args.train_steps) | {"model": name}
    return {
        "root": str(args.root),
        "frames": len(ds),
        "episodes": len(ds.episodes),
        "init_s": init_s,
        "warm_init_s": warm_init_s,
        "batch_size": args.batch_size,
        "loader": loaders,
        "train_step": train,
        "torch_threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "command": "avavla bench loader " + shlex.join(args.argv),
    }


def report(result: dict) -> None:
    print(
        f"dataset {result['root']}: {result['frames']} frames, {result['episodes']} episodes, "
        f"decoded into memory in {result['init_s']:.2f} s"
        + (f" (from the cache: {result['warm_init_s']:.3f} s)" if result["warm_init_s"] is not None else "")
    )
    print(f"{'what':44s} {'samples/s':>10s}")
    for row in result["loader"]:
        print(
            f"{'DataLoader num_workers=' + str(row['num_workers']):44s} {row['samples_per_s']:10.0f}"
            f"   (first batch {row['first_batch_s']:.2f} s)"
        )
    t = result["train_step"]
    print(
        f"{'train step ' + t['model']:44s} {t['samples_per_s']:10.0f}   ({t['ms_per_step']:.1f} ms/step, "
        f"batch {result['batch_size']}, {result['torch_threads']} threads)"
    )
    best = max(r["samples_per_s"] for r in result["loader"])
    print(
        f"loader / train-step throughput: {best / t['samples_per_s']:.1f}x "
        f"({'not ' if best > 2 * t['samples_per_s'] else ''}data-bound)"
    )
    print(f"reproduce: {result['command']}")


def cli_main(argv: list[str]) -> int:
    args = parse_args(argv)
    args.argv = list(argv)
    result = run(args)
    report(result)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0
