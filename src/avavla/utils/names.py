"""Clear errors for unknown names: every registry (presets, backbones, tasks, suites) uses these."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


def nearest(name: str, choices: Iterable[str], n: int = 3) -> list[str]:
    """The closest spellings of `name` among `choices` (best first)."""
    return difflib.get_close_matches(name, list(choices), n=n, cutoff=0.0)


def unknown_name_error(kind: str, name: object, choices: Iterable[str]) -> ValueError:
    """A ValueError naming the bad value, the nearest valid names and where to find all of them."""
    choices = sorted(choices)
    hint = ", ".join(repr(c) for c in nearest(str(name), choices))
    return ValueError(
        f"unknown {kind} {name!r}; did you mean {hint}? ({len(choices)} known: "
        f"{', '.join(choices[:12])}{', ...' if len(choices) > 12 else ''})"
    )


def lookup(kind: str, name: str, registry: dict):
    """registry[name], or a ValueError that suggests the nearest key."""
    if not isinstance(name, str) or name not in registry:
        raise unknown_name_error(kind, name, registry.keys())
    return registry[name]
