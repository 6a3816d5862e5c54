"""One natural-language instruction per Meta-World v3 task.

Wording follows the task descriptions of the Meta-World paper (Yu et al., 2019, appendix A),
rewritten as imperatives a person would say to the robot.
"""

from __future__ import annotations

import functools

from avavla.envs.suites import canonical_task

INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "pick up the basketball and dunk it into the hoop",
    "bin-picking-v3": "pick up the puck from one bin and place it into the other bin",
    "box-close-v3": "pick up the lid and close the box with it",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button from the top behind the wall",
    "button-press-v3": "press the button from the front",
    "button-press-wall-v3": "press the button behind the wall from the front",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "rotate the dial 180 degrees",
    "disassemble-v3": "pick the nut off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by rotating the lock clockwise",
    "door-open-v3": "open the door with the revolving joint",
    "door-unlock-v3": "unlock the door by rotating the lock counter-clockwise",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "pull the drawer open",
    "faucet-close-v3": "rotate the faucet clockwise",
    "faucet-open-v3": "rotate the faucet counter-clockwise",
    "hammer-v3": "hammer the screw into the wall",
    "hand-insert-v3": "insert the gripper into the hole",
    "handle-press-side-v3": "press the handle down sideways",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up sideways",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever down 90 degrees",
    "peg-insert-side-v3": "insert the peg sideways into the hole",
    "peg-unplug-side-v3": "unplug the peg sideways",
    "pick-out-of-hole-v3": "pick up the puck out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
    "plate-slide-back-side-v3": "slide the plate sideways back into the cabinet",
    "plate-slide-back-v3": "slide the plate back into the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-v3": "slide the plate into the cabinet",
    "push-back-v3": "push the puck back to the goal",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "reach the goal position behind the wall",
    "shelf-place-v3": "pick up the puck and place it onto the shelf",
    "soccer-v3": "kick the soccer ball into the goal",
    "stick-pull-v3": "grasp the stick and pull the box with it",
    "stick-push-v3": "grasp the stick and push the box with it",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-close-v3": "push the window closed",
    "window-open-v3": "push the window open",
}


def instruction_for(task: str, override: str | None = None) -> str:
    """The instruction for `task`, or `override` when given (must be a non-empty string)."""
    if override is not None:
        if not isinstance(override, str) or not override.strip():
            raise ValueError(f"instruction override must be a non-empty string, got {override!r}")
        return override
    return INSTRUCTIONS[canonical_task(task)]


@functools.cache
def _task_of_wording() -> dict[str, str]:
    """Every wording -> its task, built once."""
    from avavla.envs.wordings import WORDINGS

    return {w: task for task, ws in WORDINGS.items() for w in ws}


def training_wordings(instruction: str) -> tuple[str, ...]:
    """The wordings of `instruction`'s task that training may use (all but the held-out ones); () if unknown."""
    from avavla.envs.wordings import HELDOUT, WORDINGS

    task = _task_of_wording().get(instruction)
    return WORDINGS[task][: len(WORDINGS[task]) - HELDOUT] if task else ()


def heldout_wordings(task: str) -> tuple[str, ...]:
    """Wordings of `task` never used in training: evaluation of instructions a policy has not seen."""
    from avavla.envs.wordings import HELDOUT, WORDINGS

    return WORDINGS[canonical_task(task)][-HELDOUT:]
