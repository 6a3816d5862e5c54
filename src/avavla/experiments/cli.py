"""`avavla experiment NAME`: regenerate the Meta-World analogue of one table of the paper.

    avavla experiment --list
    avavla experiment main --scale demo                        # minutes on 2 CPU cores
    avavla experiment ablation --scale full --seeds 0,1,2      # the real run (MT10)
    avavla experiment all --scale demo                         # every experiment, in the paper's order
    avavla experiment probes --scale full --data data/mt10     # train on demonstrations collected before
    avavla experiment main --scale full --suites mt10          # main on MT10 only (MT50 trains for hours)
    avavla experiment main --scale full --suite-seeds mt50=0   # MT10 on 3 seeds, MT50 on one

Writes OUT/NAME/results.json, table.md and plots/*.png; datasets, checkpoints and finished cells go
to the cache (OUT/cache, shared by every experiment), so a killed run continues where it stopped and
experiments that need the same policy train it once. `avavla report OUT` puts every table together.
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="avavla experiment", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("name", nargs="?", help="an experiment (see --list), or 'all'")
    p.add_argument("--list", action="store_true", help="list the experiments and the paper table each regenerates")
    p.add_argument("--scale", default="demo", help="demo (minutes on 2 cores) or full (MT10 / MT50, hours)")
    p.add_argument("--seeds", help="comma-separated training seeds (default: the scale's; seeds: 0,1,2)")
    p.add_argument("--out", help="results folder (default runs/experiments/<scale>)")
    p.add_argument("--cache", help="datasets, checkpoints and cells (default OUT/cache)")
    p.add_argument(
        "--data",
        help="an existing dataset of the scale's first suite (e.g. from `avavla collect`) instead of collecting "
        "one; checkpoints are keyed by its metadata, so they are not shared with runs on collected data",
    )
    p.add_argument(
        "--suites",
        help="comma-separated suites of the scale to run, the first one the benchmark (default: all of the "
        "scale's; full: mt10,mt50). Only `main` reads more than the first: `main --suites mt10` skips MT50",
    )
    p.add_argument(
        "--suite-seeds",
        action="append",
        default=[],
        metavar="SUITE=SEEDS",
        help="training seeds of a later suite of `main` where they differ from --seeds, e.g. mt50=0 (MT50's BC "
        "takes ~1 h per seed on 2 cores); repeatable",
    )
    p.add_argument("--no-progress", action="store_true")
    return p


def parse_seeds(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise ValueError(f"--seeds {text!r}: expected comma-separated integers like 0,1,2") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ValueError(f"--seeds {text!r}: give distinct non-negative integers")
    return seeds


def parse_suite_seeds(items: list[str]) -> dict[str, tuple[int, ...]]:
    out = {}
    for item in items:
        name, sep, seeds = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ValueError(f"--suite-seeds {item!r}: expected SUITE=SEEDS like mt50=0 or mt50=0,1")
        if name in out:
            raise ValueError(f"--suite-seeds: {name!r} is given twice")
        try:
            out[name] = parse_seeds(seeds)
        except ValueError as exc:
            raise ValueError(f"--suite-seeds {item!r}: {exc}") from None
    return out


def list_text() -> str:
    from avavla.experiments import EXPERIMENTS

    width = max(len(n) for n in EXPERIMENTS)
    return "\n".join(f"{name:<{width}}  {e.paper_table:<26} {e.title}" for name, e in EXPERIMENTS.items())


def cli_main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    from avavla.experiments import EXPERIMENTS, get_scale
    from avavla.experiments.cache import Cache
    from avavla.experiments.runner import print_summary, run_experiment
    from avavla.utils.names import lookup

    if args.list or not args.name:
        print(list_text())
        return 0
    try:
        scale = get_scale(args.scale)
        names = list(EXPERIMENTS) if args.name == "all" else [lookup("experiment", args.name, EXPERIMENTS).name]
        given = parse_seeds(args.seeds) if args.seeds else None
        if args.suites:
            scale = scale.only_suites([n.strip() for n in args.suites.split(",") if n.strip()])
        if args.suite_seeds:
            scale = scale.with_suite_seeds(parse_suite_seeds(args.suite_seeds))
        if args.data:
            try:
                Cache.given(args.data)  # a clear error now, not after the first experiment's other cells
            except ValueError as exc:
                raise ValueError(f"--data: {exc}") from None
            scale = dataclasses.replace(scale, data_root=args.data)
    except ValueError as exc:
        raise SystemExit(f"avavla experiment: {exc}") from None
    out = args.out or f"runs/experiments/{scale.name}"
    cache = Cache(args.cache or f"{out}/cache", progress=not args.no_progress)
    for name in names:
        seeds = given or (scale.seeds_experiment if name == "seeds" else scale.seeds)
        command = (
            f"avavla experiment {name} --scale {scale.name} --seeds {','.join(map(str, seeds))} --out {out}"
            + (f" --cache {args.cache}" if args.cache else "")
            + (f" --data {args.data}" if args.data else "")
            + (f" --suites {args.suites}" if args.suites else "")
            + "".join(f" --suite-seeds {shlex.quote(x)}" for x in args.suite_seeds)
        )
        try:
            results = run_experiment(EXPERIMENTS[name], scale, seeds, out, cache, not args.no_progress, command)
        except ValueError as exc:
            raise SystemExit(f"avavla experiment {name}: {exc}") from None
        print_summary(results)
        print(f"wrote {out}/{name}/results.json, table.md, plots/")
    print(f"report: avavla report {out}\nreproduce: avavla experiment {shlex.join(argv)}", file=sys.stderr)
    return 0
