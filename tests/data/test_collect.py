"""Collection orchestration: atomic output, resume after a kill, restart on changed settings, failures.

The simulator is replaced by synthetic episodes here; tests/data/test_collect_sim.py runs the real one.
"""

from __future__ import annotations

import json

import pytest

from avavla.data import collect as collect_mod
from avavla.data import load_meta
from avavla.data.collect import CollectConfig, collect
from avavla.data.features import metaworld_features
from avavla.data.synthetic import synthetic_episode
from avavla.data.writer import atomic_write_text, write_shard


class FakeExpert:
    """Stands in for `run_slot`: writes a synthetic shard, optionally dies after `die_after` calls."""

    def __init__(self, die_after: int | None = None, fail: set | None = None):
        self.calls, self.die_after, self.fail = [], die_after, fail or set()

    def __call__(self, slot, cfg, work):
        if self.die_after is not None and len(self.calls) >= self.die_after:
            raise KeyboardInterrupt  # what a Ctrl-C or a dying pool looks like to collect()
        self.calls.append((slot.task, slot.index))
        if (slot.task, slot.index) in self.fail:
            atomic_write_text(slot.stem(work).with_suffix(".failed.json"), json.dumps({"failed_seeds": [1, 2, 3]}))
            return {"task": slot.task, "kept": False, "failed": 3, "frames": 30, "seconds": 0.0}
        ep = synthetic_episode(
            slot.task, 6 + slot.index, cameras=cfg.cameras, image_size=cfg.image_size, seed=slot.index
        )
        ep.meta.update(attempts=1, failed_seeds="[]")
        write_shard(slot.stem(work), ep, metaworld_features(cfg.cameras, cfg.image_size))
        return {"task": slot.task, "kept": True, "failed": 0, "frames": ep.length, "seconds": 0.0}


def _cfg(tmp_path, **kw):
    return CollectConfig(
        **{
            "suite": "reach,push",
            "episodes_per_task": 3,
            "out": str(tmp_path / "ds"),
            "workers": 0,
            "image_size": 16,
            **kw,
        }
    )


def test_kill_leaves_no_dataset_and_rerun_resumes(tmp_path, monkeypatch):
    cfg = _cfg(tmp_path)
    monkeypatch.setattr(collect_mod, "run_slot", FakeExpert(die_after=4))
    with pytest.raises(KeyboardInterrupt):
        collect(cfg)
    out, work = tmp_path / "ds", tmp_path / "ds.partial"
    assert not out.exists()
    assert len(list(work.glob("shards/*/*.json"))) == 4
    # debris of a worker killed mid-write and of a finalize killed before its rename
    (work / "shards/push-v3/ep-0001.parquet.partial").write_bytes(b"half")
    (work / "shards/push-v3/ep-0002.parquet").write_bytes(b"orphan without marker")
    (tmp_path / "ds.tmp-deadbeef").mkdir()

    rerun = FakeExpert()
    monkeypatch.setattr(collect_mod, "run_slot", rerun)
    collect(cfg)
    assert rerun.calls == [("push-v3", 1), ("push-v3", 2)]
    meta = load_meta(out)
    assert meta.info["total_episodes"] == 6
    assert list(meta.episodes["task_name"]) == ["reach-v3"] * 3 + ["push-v3"] * 3
    assert not work.exists() and not (tmp_path / "ds.tmp-deadbeef").exists()

    again = FakeExpert()
    monkeypatch.setattr(collect_mod, "run_slot", again)
    collect(cfg)  # complete: nothing to do
    assert again.calls == []


def test_changed_settings_restart_cleanly(tmp_path, monkeypatch):
    monkeypatch.setattr(collect_mod, "run_slot", FakeExpert(die_after=2))
    with pytest.raises(KeyboardInterrupt):
        collect(_cfg(tmp_path))
    fresh = FakeExpert()
    monkeypatch.setattr(collect_mod, "run_slot", fresh)
    collect(_cfg(tmp_path, seed=7))
    assert len(fresh.calls) == 6
    assert load_meta(tmp_path / "ds").info["collection"]["config"]["seed"] == 7


def test_a_dataset_made_with_other_settings_is_an_error_not_done(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(collect_mod, "run_slot", FakeExpert())
    collect(_cfg(tmp_path, cameras=("corner2", "topview")))
    again = FakeExpert()
    monkeypatch.setattr(collect_mod, "run_slot", again)
    collect(_cfg(tmp_path, cameras=("topview",)))  # a subset of its cameras: the same dataset, nothing to do
    assert again.calls == [] and "complete dataset already there" in capsys.readouterr().out
    with pytest.raises(
        ValueError,
        match=r"suite 'reach,push' \(2 tasks\) there, 'reach' \(1 tasks\) asked; "
        r"cameras \['corner2', 'topview'\] there, \['behindGripper'\] asked are not; "
        r"image size 16 there, 32 asked",
    ):
        collect(_cfg(tmp_path, suite="reach", cameras=("corner2", "behindGripper"), image_size=32))
    with pytest.raises(ValueError, match="hold_steps 0 there, 10 asked"):  # demos that end at success
        collect(_cfg(tmp_path, cameras=("corner2",), hold_steps=10))
    with pytest.raises(ValueError, match="action_noise 0.0 there, 0.3 asked"):  # clean demos, DART asked
        collect(_cfg(tmp_path, cameras=("corner2",), action_noise=0.3))
    argv = [
        "--suite",
        "reach,push",
        "--out",
        str(tmp_path / "ds"),
        "--image-size",
        "16",
        "--cameras",
        "corner2",
        "--workers",
        "0",
        "--episodes-per-task",
        "5",
    ]
    with pytest.raises(SystemExit, match="^avavla collect: .*3 episodes per task there, 5 asked") as exit_:
        collect_mod.cli_main(argv)
    assert exit_.value.code != 0 and again.calls == []


def test_failed_slots_dropped_and_counted(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(collect_mod, "run_slot", FakeExpert(fail={("reach-v3", 1)}))
    collect(_cfg(tmp_path))
    info = load_meta(tmp_path / "ds").info
    assert info["total_episodes"] == 5
    assert info["collection"]["failed_attempts"] == {"reach-v3": 3, "push-v3": 0}
    assert info["collection"]["missing_episodes"] == {"reach-v3": 1}
    assert "failed expert attempts dropped: 3" in capsys.readouterr().out


def test_bad_settings_rejected(tmp_path):
    with pytest.raises(ValueError, match="did you mean"):
        _cfg(tmp_path, suite="mt11")
    with pytest.raises(ValueError, match="camera"):
        _cfg(tmp_path, cameras=("corner9",))
    with pytest.raises(ValueError, match="episodes_per_task=500 x max_attempts=3"):
        _cfg(tmp_path, episodes_per_task=500)


def test_collection_seeds_below_eval_range():
    from avavla.data.expert import collection_seed
    from avavla.envs import is_eval_seed

    seeds = {collection_seed(s, e, a, 3) for s in range(12) for e in range(50) for a in range(3)}
    assert not any(is_eval_seed(x) for x in seeds)
    assert len({collection_seed(0, e, a, 3) for e in range(50) for a in range(3)}) == 150  # distinct in a run


def test_command_line_flags(tmp_path):
    cfg = collect_mod.parse_args(
        [
            "--suite",
            "reach",
            "--out",
            str(tmp_path / "x"),
            "--cameras",
            "corner2,topview",
            "--episodes-per-task",
            "2",
            "--workers",
            "0",
            "--image-size",
            "32",
            "--seed",
            "3",
        ]
    )
    assert cfg.tasks == ["reach-v3"] and cfg.cameras == ("corner2", "topview")
    assert (cfg.episodes_per_task, cfg.workers, cfg.image_size, cfg.seed) == (2, 0, 32, 3)


def test_config_file_gives_the_defaults_and_flags_win(tmp_path):
    config = tmp_path / "mt.json"
    config.write_text(
        json.dumps(
            {
                "preset": "small",
                "suite": "reach",
                "data": {"root": str(tmp_path / "d"), "action_noise": 0.3},
                "model": {"cameras": ["corner2"], "image_size": 32},
            }
        )
    )
    cfg = collect_mod.parse_args(["--config", str(config), "--workers", "0"])
    assert (cfg.tasks, cfg.out, cfg.cameras, cfg.image_size) == (["reach-v3"], str(tmp_path / "d"), ("corner2",), 32)
    assert cfg.action_noise == 0.3  # the recipe's DART noise travels with the config
    assert collect_mod.parse_args(["--config", str(config), "--action-noise", "0"]).action_noise == 0.0
    assert collect_mod.parse_args(["--out", str(tmp_path / "e")]).action_noise == 0.0  # no config: clean demos
    config.write_text(json.dumps({"preset": "small", "data": {"action_noise": -1}}))
    with pytest.raises(ValueError, match="action_noise"):
        collect_mod.parse_args(["--config", str(config)])


# ---- only what collect made is reused or deleted (issue 10) -------------------------------------


def test_an_unmarked_partial_folder_is_refused_untouched(tmp_path, monkeypatch):
    work = tmp_path / "ds.partial"
    (work / "shards").mkdir(parents=True)
    (work / "thesis.tex").write_text("years of work")
    (work / "collect_config.json").write_text("{}")  # not even the old key file makes it ours
    monkeypatch.setattr(collect_mod, "run_slot", FakeExpert())
    with pytest.raises(FileExistsError, match=r"ds.partial exists but was not made by avavla collect.*nothing was"):
        collect(_cfg(tmp_path))
    assert (work / "thesis.tex").read_text() == "years of work"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds.partial"]


def test_the_work_folder_carries_its_marker(tmp_path, monkeypatch):
    cfg = _cfg(tmp_path)
    monkeypatch.setattr(collect_mod, "run_slot", FakeExpert(die_after=1))
    with pytest.raises(KeyboardInterrupt):
        collect(cfg)
    marker = tmp_path / "ds.partial" / collect_mod.WORK_MARKER
    assert json.loads(marker.read_text()) == json.loads(json.dumps(cfg.resume_key()))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no half-made folder left


@pytest.mark.parametrize("name", ["ds[12]", "d*", "ds?"])
def test_glob_characters_in_out_touch_no_other_folder(tmp_path, monkeypatch, name):
    bystanders = ["ds1.tmp-deadbeef", "ds.tmp-deadbeef", "dx.tmp-01234567", "ds2.partial"]
    for b in bystanders:
        (tmp_path / b).mkdir()
        (tmp_path / b / "keep").write_text("mine")
    monkeypatch.setattr(collect_mod, "run_slot", FakeExpert(die_after=1))
    with pytest.raises(KeyboardInterrupt):
        collect(_cfg(tmp_path, out=str(tmp_path / name)))
    (tmp_path / f"{name}.tmp-0badcafe").mkdir()  # a finalize killed before its rename: this one is ours
    monkeypatch.setattr(collect_mod, "run_slot", FakeExpert())
    collect(_cfg(tmp_path, out=str(tmp_path / name)))
    assert load_meta(tmp_path / name).info["total_episodes"] == 6
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(bystanders + [name])
    assert all((tmp_path / b / "keep").read_text() == "mine" for b in bystanders)
