"""The cache's keys and cells: what is shared, what is recomputed, and that a killed cell leaves nothing done."""

import dataclasses
import json

import pytest

from avavla.experiments.cache import Cache, config_delta, digest, replace_fields, stage_keys
from avavla.training.config import STAGES, TrainConfig

DATA = {"collect": {"suite": "reach-v3", "episodes_per_task": 2}}


def keys(cfg, data=DATA, stages=STAGES, skip=()):
    return stage_keys(cfg, data, stages, skip)


def test_stage_keys_share_the_stages_two_recipes_have_in_common():
    base = TrainConfig.preset_config("tiny")
    no_smooth = replace_fields(base, {"ppo.smoothness_coef": 0.0})
    full, other = keys(base), keys(no_smooth)
    assert full[:2] == other[:2] and full[2] != other[2] and full[3] != other[3]  # BC + warmup shared
    no_rl = keys(base, skip=("ppo",))
    assert no_rl[:2] == full[:2] and no_rl[2] != full[2]  # PPO skipped is another stage 3
    warm = replace_fields(base, {"warmup.smoothness": 0.0})
    assert keys(warm)[0] == full[0] and keys(warm)[1] != full[1]


def test_stage_keys_follow_seed_and_data_but_not_paths():
    base = TrainConfig.preset_config("tiny")
    full = keys(base)
    assert all(a != b for a, b in zip(full, keys(replace_fields(base, {"seed": 1}))))
    assert all(a != b for a, b in zip(full, keys(base, data={"collect": {"suite": "push-v3"}})))
    moved = replace_fields(base, {"out_dir": "elsewhere", "data.root": "/other/copy", "data.num_workers": 2})
    assert keys(moved) == full


@dataclasses.dataclass
class _Section:
    lr: float = 1e-3
    cameras: tuple = ("corner",)


@dataclasses.dataclass
class _SectionWithNewField(_Section):
    clip: float = 0.2  # a field added later, whose default keeps the old behaviour


@dataclasses.dataclass
class _Config:
    section: _Section = dataclasses.field(default_factory=lambda: _Section(lr=3e-4))
    seed: int = 0


def test_config_delta_keeps_only_what_differs_from_the_field_defaults():
    assert config_delta(_Config()) == {}  # the factory's lr 3e-4 is the default, not the class's 1e-3
    assert config_delta(_Config(_Section(lr=1e-3), seed=2)) == {"section": {"lr": 1e-3}, "seed": 2}
    assert config_delta(_Config(_Section(lr=3e-4, cameras=["corner"]))) == {}  # a tuple saved as a list
    # a field added with a default: an old config's delta is unchanged, a changed value shows
    assert config_delta(_SectionWithNewField(lr=0.1)) == config_delta(_Section(lr=0.1)) == {"lr": 0.1}
    assert config_delta(_SectionWithNewField(clip=0.3)) == {"clip": 0.3}
    # a section of another type than its default names its type, even at that type's defaults
    assert config_delta(_Config(_SectionWithNewField(lr=3e-4))) == {
        "section": {"__type__": "_SectionWithNewField", "lr": 3e-4}
    }


def test_stage_keys_ignore_fields_at_their_defaults():
    base = TrainConfig.preset_config("tiny")
    full = keys(base)
    same = replace_fields(base, {"ppo.optimizer": "adam", "model.cameras": list(base.model.cameras)})
    assert keys(same) == full  # set to its default, or a tuple given as a list: the same checkpoints
    assert keys(base.with_policy("cot")) != full  # another model class at equal shared fields: another policy


def test_replace_fields_is_nested_and_validated():
    cfg = replace_fields(TrainConfig.preset_config("tiny"), {"bc.steps": 7, "model.max_steps": 4, "seed": 3})
    assert (cfg.bc.steps, cfg.model.max_steps, cfg.seed) == (7, 4, 3)
    with pytest.raises(ValueError, match="did you mean 'steps'"):
        replace_fields(cfg, {"bc.stpes": 1})
    with pytest.raises(ValueError, match="min_steps"):  # the config's own validation runs
        replace_fields(cfg, {"model.max_steps": 0})


def test_cell_is_computed_once_and_a_failed_one_again(tmp_path):
    cache = Cache(tmp_path, progress=False, log=lambda _: None)
    calls = []

    def compute(folder):
        calls.append(folder)
        (folder / "data.txt").write_text("x")
        return {"value": len(calls)}

    first = cache.cell("demo", {"a": 1}, compute)
    again = cache.cell("demo", {"a": 1}, compute)
    assert first["value"] == again["value"] == 1 and len(calls) == 1
    assert json.loads((tmp_path / first["cell"] / "key.json").read_text()) == {"a": 1}
    assert cache.cell("demo", {"a": 2}, compute)["value"] == 2  # another key, another cell

    def killed(folder):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        cache.cell("demo", {"a": 3}, killed)
    folder = tmp_path / "cells" / "demo" / digest({"a": 3})
    assert folder.is_dir() and not (folder / "result.json").exists()  # not done: the next run computes it
    assert cache.cell("demo", {"a": 3}, compute)["value"] == 3


def test_cell_logs_what_it_computes_before_it_starts_and_nothing_once_done(tmp_path):
    lines = []
    cache = Cache(tmp_path, progress=False, log=lines.append)
    key = {"checkpoint": "ab12", "row": {"recipe": "full", "depth": None}, "seed": 0}
    key["perturbations"] = [["lighting", 3.0]]
    started = []
    cache.cell("eval", key, lambda folder: started.append(list(lines)) or {"value": 1})
    folder = tmp_path / "cells" / "eval" / digest(key)
    assert started == [[f"cell eval (recipe=full seed=0 perturbations=lighting:3.0) -> {folder}"]]
    assert len(lines) == 2 and lines[1].startswith("cell eval done in ")
    cache.cell("eval", key, lambda folder: {"value": 2})
    assert len(lines) == 2  # a finished cell is read, not announced


def test_checkpoint_refuses_stages_out_of_pipeline_order(tmp_path):
    cache = Cache(tmp_path, progress=False, log=lambda _: None)
    with pytest.raises(ValueError, match="pipeline order"):
        cache.checkpoint(TrainConfig.preset_config("tiny"), ("warmup",), DATA)


def test_given_dataset_is_identified_by_its_metadata(tmp_path):
    from avavla.data import make_synthetic_dataset

    root = make_synthetic_dataset(tmp_path / "ds", episodes_per_task=1, tasks=("reach-v3",))
    _, identity = Cache.given(root)
    assert Cache.given(root)[1] == identity and set(identity["files"]) == {"info.json", "stats.json"}
    with pytest.raises(ValueError, match="not a dataset"):
        Cache.given(tmp_path)


@pytest.mark.parametrize("suite", [0, 1])
def test_full_scale_recipes_are_the_config_files(suite):
    """--scale full trains what `make mt10` / `make mt50` train (configs/*.json), written out in scale.py."""
    from pathlib import Path

    from avavla.experiments import SCALES

    s = SCALES["full"].suites[suite]
    path = Path(__file__).resolve().parents[2] / "configs" / f"{s.suite}.json"
    if not path.is_file():
        pytest.skip(f"{path} is not in this checkout")
    ours = replace_fields(TrainConfig.preset_config(SCALES["full"].preset), {**s.sets, "suite": s.suite})
    theirs = TrainConfig.load(path)
    drop = lambda c: {k: v for k, v in dataclasses.asdict(c).items() if k not in ("out_dir", "data")}  # noqa: E731
    assert drop(ours) == drop(theirs)
    for name in ("val_fraction", "sampling", "action_noise"):  # the data recipe, not its paths
        assert getattr(ours.data, name) == getattr(theirs.data, name), name


def test_collection_takes_the_recipes_dart_noise_and_is_another_dataset(tmp_path, monkeypatch):
    import avavla.data.collect as collect_mod

    made = []
    monkeypatch.setattr(collect_mod, "collect", lambda cfg: made.append(cfg))  # record, do not simulate
    cache = Cache(tmp_path, log=lambda msg: None)
    clean = cache.collected("reach-v3", 2, 32, ("corner2",), 0)
    dart = cache.collected("reach-v3", 2, 32, ("corner2",), 0, action_noise=0.3)
    assert [c.action_noise for c in made] == [0.0, 0.3]
    assert clean[0] != dart[0] and clean[1] != dart[1]  # its own folder and its own checkpoint identity
