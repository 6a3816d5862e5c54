"""Task names, benchmark suites and difficulty groups for Meta-World v3.

Kept free of MuJoCo imports so that data and training code can resolve suites cheaply;
`tests/envs/test_suites.py` checks these lists against metaworld's own registry.
"""

from __future__ import annotations

from avavla.utils.names import unknown_name_error

# Difficulty groups as published with the Meta-World MT50 VLA protocol (docs/architecture.md, section 3).
GROUPS: dict[str, tuple[str, ...]] = {
    "easy": (
        "button-press",
        "button-press-topdown",
        "button-press-topdown-wall",
        "button-press-wall",
        "coffee-button",
        "dial-turn",
        "door-close",
        "door-lock",
        "door-open",
        "door-unlock",
        "drawer-close",
        "drawer-open",
        "faucet-close",
        "faucet-open",
        "handle-press",
        "handle-press-side",
        "handle-pull",
        "handle-pull-side",
        "lever-pull",
        "plate-slide",
        "plate-slide-back",
        "plate-slide-back-side",
        "plate-slide-side",
        "reach",
        "reach-wall",
        "window-close",
        "window-open",
        "peg-unplug-side",
    ),
    "medium": (
        "basketball",
        "bin-picking",
        "box-close",
        "coffee-pull",
        "coffee-push",
        "hammer",
        "peg-insert-side",
        "push-wall",
        "soccer",
        "sweep",
        "sweep-into",
    ),
    "hard": ("assembly", "hand-insert", "pick-out-of-hole", "pick-place", "push", "push-back"),
    "very_hard": ("shelf-place", "disassemble", "stick-pull", "stick-push", "pick-place-wall"),
}
GROUPS = {g: tuple(f"{t}-v3" for t in tasks) for g, tasks in GROUPS.items()}

# metaworld.env_dict.MT10_V3, in metaworld's order.
MT10: tuple[str, ...] = tuple(
    f"{t}-v3"
    for t in (
        "reach",
        "push",
        "pick-place",
        "door-open",
        "drawer-open",
        "drawer-close",
        "button-press-topdown",
        "peg-insert-side",
        "window-open",
        "window-close",
    )
)

ALL_TASKS: tuple[str, ...] = tuple(sorted(t for tasks in GROUPS.values() for t in tasks))

SUITES: dict[str, tuple[str, ...]] = {"mt10": MT10, "mt50": ALL_TASKS, **GROUPS}

_GROUP_OF = {t: g for g, tasks in GROUPS.items() for t in tasks}


def canonical_task(name: str) -> str:
    """'pick-place' or 'pick-place-v3' -> 'pick-place-v3'; unknown names raise with suggestions."""
    if not isinstance(name, str):
        raise unknown_name_error("Meta-World task", name, ALL_TASKS)
    full = name if name.endswith("-v3") else f"{name}-v3"
    if full not in _GROUP_OF:
        raise unknown_name_error("Meta-World task", name, ALL_TASKS)
    return full


def resolve_suite(name: str) -> list[str]:
    """Task names (with -v3) of a suite ('mt10', 'mt50', a difficulty group) or a single task.

    A comma-separated list of tasks and suites is also accepted ("reach,push-v3,hard");
    duplicates are dropped, keeping the first occurrence.
    """
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"suite must be a non-empty string, got {name!r}")
    tasks: list[str] = []
    for part in (p.strip() for p in name.split(",")):
        key = part.lower()
        if key in SUITES:
            tasks.extend(SUITES[key])
        elif (part if part.endswith("-v3") else f"{part}-v3") in _GROUP_OF:
            tasks.append(canonical_task(part))
        else:
            raise unknown_name_error("suite or task", part, [*SUITES, *ALL_TASKS])
    return list(dict.fromkeys(tasks))


def task_group(task: str) -> str:
    """Difficulty group ('easy', 'medium', 'hard', 'very_hard') of a task."""
    return _GROUP_OF[canonical_task(task)]
