"""`avavla` command line: one entry point, each subcommand owned by the module that implements it.

Subcommand modules expose `cli_main(argv: list[str]) -> int` and build their own argparse parser,
so `avavla <cmd> --help` is exactly that module's interface. Imports are lazy: `avavla bench latency`
must not pay for importing MuJoCo.
"""

from __future__ import annotations

import importlib
import sys

from avavla.utils.names import unknown_name_error

# command words -> module whose cli_main handles the rest of argv
COMMANDS: dict[tuple[str, ...], str] = {
    ("demo",): "avavla.demo",
    ("train",): "avavla.training.cli",
    ("collect",): "avavla.data.collect",
    ("eval",): "avavla.evaluation.cli",
    ("compare",): "avavla.evaluation.compare",
    ("plot",): "avavla.evaluation.plot",
    ("serve",): "avavla.serving.server",
    ("bench", "latency"): "avavla.bench.latency",
    ("bench", "envs"): "avavla.bench.envs",
    ("bench", "loader"): "avavla.bench.loader",
    ("bench", "serve"): "avavla.bench.serve",
}

USAGE = "usage: avavla <command> [options]\n\ncommands:\n" + "\n".join(
    f"  {' '.join(words)}" for words in COMMANDS
)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    for words, module in sorted(COMMANDS.items(), key=lambda kv: -len(kv[0])):
        if tuple(argv[: len(words)]) == words:
            return int(importlib.import_module(module).cli_main(argv[len(words) :]) or 0)
    given = " ".join(argv[:2]) if argv[0] == "bench" else argv[0]
    raise SystemExit(str(unknown_name_error("command", given, [" ".join(w) for w in COMMANDS])))


if __name__ == "__main__":
    sys.exit(main())
