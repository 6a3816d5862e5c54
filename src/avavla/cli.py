"""`avavla` command line: one entry point, each subcommand owned by the module that implements it.

Subcommand modules expose `cli_main(argv: list[str]) -> int` and build their own argparse parser,
so `avavla <cmd> --help` is exactly that module's interface. Imports are lazy: `avavla bench latency`
must not pay for importing MuJoCo.
"""

from __future__ import annotations

import importlib
import os
import sys

from avavla.utils.names import unknown_name_error

# command words -> module whose cli_main handles the rest of argv
COMMANDS: dict[tuple[str, ...], str] = {
    ("demo",): "avavla.demo",
    ("train",): "avavla.training.cli",
    ("collect",): "avavla.data.collect",
    ("convert",): "avavla.data.convert_libero",
    ("eval",): "avavla.evaluation.cli",
    ("compare",): "avavla.evaluation.compare",
    ("plot",): "avavla.evaluation.plot",
    ("curve",): "avavla.evaluation.curve",
    ("serve",): "avavla.serving.server",
    ("bench", "latency"): "avavla.bench.latency",
    ("bench", "envs"): "avavla.bench.envs",
    ("bench", "loader"): "avavla.bench.loader",
    ("bench", "serve"): "avavla.bench.serve",
    ("experiment",): "avavla.experiments.cli",
    ("report",): "avavla.experiments.report",
}

# one line each for `avavla --help` (written here: importing the modules for their docstrings is slow)
DESCRIPTIONS: dict[tuple[str, ...], str] = {
    ("demo",): "the whole method end to end on a few tasks: collect, train 4 stages, evaluate, report",
    ("train",): "train one stage or all four (BC, latent warmup, PPO, exit-gate calibration)",
    ("collect",): "scripted-expert demonstrations of a Meta-World suite as a LeRobot v3 dataset",
    ("convert",): "LIBERO's original HDF5 demonstrations as a LeRobot v3 dataset",
    ("eval",): "success rates of a policy on a Meta-World or LIBERO suite (OUT/eval_info.json)",
    ("compare",): "several evaluations side by side, with 95% intervals",
    ("curve",): "closed-loop success and reasoning iterations of a Stage 3 run against env steps",
    ("plot",): "PNG plots of a training run: curves per stage, the calibration sweep, success per task",
    ("serve",): "a websocket policy server robots can call (openpi's protocol)",
    ("bench", "latency"): "the paper's latency table: adaptive exit against fixed depths (and CoT)",
    ("bench", "envs"): "rendered frames/s of one env in-process against N workers",
    ("bench", "loader"): "is training data-bound? loader samples/s against a training step's",
    ("bench", "serve"): "the policy server under concurrent clients, with and without batching",
    ("experiment",): "regenerate one table of the paper on Meta-World (--list: all twelve)",
    ("report",): "one markdown report of the experiments in a folder, beside the paper's numbers",
}


def usage() -> str:
    width = max(len(" ".join(w)) for w in COMMANDS)
    lines = [f"  {' '.join(w):<{width}}  {DESCRIPTIONS.get(w, '')}".rstrip() for w in COMMANDS]
    return (
        "usage: avavla <command> [options]    (avavla <command> --help: its options)\n"
        "       avavla --version\n\ncommands:\n" + "\n".join(lines)
    )


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed("avavla")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0
    if argv[0] in ("-V", "--version"):
        print(f"avavla {version()}")
        return 0
    if "--no-progress" in argv:  # the bars of the libraries a command loads too (transformers reads it at import)
        os.environ["HF_HUB_DISABLE_PROGRESS_BARS"] = "1"
    for words, module in sorted(COMMANDS.items(), key=lambda kv: -len(kv[0])):
        if tuple(argv[: len(words)]) == words:
            try:
                return int(importlib.import_module(module).cli_main(argv[len(words) :]) or 0)
            except BrokenPipeError:  # `avavla train --help | head`: the reader left early
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
                return 1
    given = " ".join(argv[:2]) if argv[0] == "bench" else argv[0]
    raise SystemExit(str(unknown_name_error("command", given, [" ".join(w) for w in COMMANDS])))


if __name__ == "__main__":
    sys.exit(main())
