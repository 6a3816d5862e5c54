"""Feature schema of the demonstration datasets: keys, dtypes, shapes and names (LeRobot v3 `features`).

One schema is written into meta/info.json by the writer and checked by the loader, so the two cannot
drift. Everything under `label.` is privileged (simulator state or hindsight) and exists for
supervision, probes and the explicit-CoT baseline; policies must only read `observation.*`.
"""

from __future__ import annotations

IMAGE_PREFIX = "observation.images."
STATE_KEY = "observation.state"
ACTION_KEY = "action"
PREV_ACTION_KEY = "observation.prev_action"  # made by the loader, never stored
ACTION_PAD_KEY = "action_is_pad"  # made by the loader, never stored

# Bookkeeping columns every LeRobot v3 dataset has.
INDEX_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")

# Phase ids of `label.phase` (see avavla.data.labels.expert_phases for the rule).
PHASES = ("reach", "grasp", "move", "place")

XYZ = ["x", "y", "z"]
STATE_NAMES = ["hand_x", "hand_y", "hand_z", "gripper_opening"]
ACTION_NAMES = ["delta_x", "delta_y", "delta_z", "grab_effort"]
FULL_STATE_DIM = 39  # metaworld's observation vector: [0:3] hand, [3] gripper, [4:7] object, [36:39] goal


def image_key(camera: str) -> str:
    """The feature key of a camera's images, e.g. 'observation.images.corner2'."""
    return IMAGE_PREFIX + camera


def camera_of(key: str) -> str:
    """The camera name of an image feature key."""
    return key[len(IMAGE_PREFIX) :]


def _feat(dtype: str, shape: list[int], names: list[str] | None = None) -> dict:
    return {"dtype": dtype, "shape": shape, "names": names}


def image_feature(height: int, width: int) -> dict:
    """An RGB image feature stored as PNG bytes inside the data parquet (LeRobot dtype 'image')."""
    return _feat("image", [height, width, 3], ["height", "width", "channels"])


def metaworld_features(cameras: tuple[str, ...] | list[str], image_size: int) -> dict[str, dict]:
    """The full feature dict of a Meta-World expert dataset (what `avavla collect` writes)."""
    feats = {image_key(cam): image_feature(image_size, image_size) for cam in cameras}
    feats.update(
        {
            STATE_KEY: _feat("float32", [4], STATE_NAMES),
            ACTION_KEY: _feat("float32", [4], ACTION_NAMES),
            "next.reward": _feat("float32", [1]),
            "next.success": _feat("bool", [1]),
            "next.done": _feat("bool", [1]),
            "label.ee_pos": _feat("float32", [3], XYZ),
            "label.gripper_closed": _feat("bool", [1]),
            "label.progress": _feat("float32", [1]),
            "label.phase": _feat("int64", [1], list(PHASES)),
            "label.obj_pos": _feat("float32", [3], XYZ),
            "label.goal_pos": _feat("float32", [3], XYZ),
            "label.target_pos": _feat("float32", [3], XYZ),
            "label.full_state": _feat("float32", [FULL_STATE_DIM]),
            "label.reasoning": _feat("string", [1]),
        }
    )
    feats.update(index_features())
    return feats


def index_features() -> dict[str, dict]:
    """The bookkeeping features, typed as LeRobot writes them."""
    return {
        "timestamp": _feat("float32", [1]),
        "frame_index": _feat("int64", [1]),
        "episode_index": _feat("int64", [1]),
        "index": _feat("int64", [1]),
        "task_index": _feat("int64", [1]),
    }


def is_image(feature: dict) -> bool:
    """True for camera streams, stored as images or as video."""
    return feature["dtype"] in ("image", "video")


def is_numeric(feature: dict) -> bool:
    """True for features that get normalisation statistics."""
    return feature["dtype"] in ("float32", "float64", "int64", "int32", "bool")
