"""StageRun checkpoints: trainer state round-trips through torch.load(weights_only=True), and a planted
pickle is refused without running its code (issue 10)."""

import json
import math
import os
import pathlib
import pickle
import random
import subprocess
import sys

import numpy as np
import pytest
import torch

from avavla.config import AVAConfig
from avavla.policy import AVAPolicy
from avavla.training.config import SupervisedConfig
from avavla.training.run import STATE_PT, JsonlLogger, StageRun
from avavla.training.supervised import EMA, cosine_schedule
from avavla.utils.fake import fake_obs


class Planted:
    """Unpickling this writes a marker file: what a malicious trainer_state.pt would do instead."""

    def __init__(self, marker: pathlib.Path):
        self.marker = marker

    def __reduce__(self):
        return pathlib.Path.write_text, (self.marker, "code ran")


def _stage(tmp_path) -> StageRun:
    return StageRun(
        "bc", tmp_path / "run", JsonlLogger(tmp_path / "run" / "log.jsonl", enabled=False), show_progress=False
    )


def _trainer(seed: int) -> tuple[AVAPolicy, dict]:
    torch.manual_seed(seed)
    policy = AVAPolicy(AVAConfig.preset("tiny"))
    params = [p for p in policy.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-3)
    objects = {
        "optimizer": optimizer,
        "scheduler": cosine_schedule(optimizer, SupervisedConfig(steps=10)),
        "ema": EMA(params, 0.9),
    }
    return policy, objects


def _train_step(policy, objects) -> None:
    loss, _ = policy(fake_obs(policy.config, 2, with_action=True))
    loss.backward()
    objects["optimizer"].step()
    objects["scheduler"].step()
    objects["optimizer"].zero_grad()
    objects["ema"].update()


def _draws() -> tuple:
    return random.random(), np.random.rand(3).tolist(), np.random.randn(), torch.rand(3).tolist()


def test_trainer_state_round_trips(tmp_path):
    run = _stage(tmp_path)
    policy, objects = _trainer(0)
    _train_step(policy, objects)
    random.seed(1), np.random.seed(1), torch.manual_seed(1)
    np.random.randn()  # leaves numpy with a cached gaussian, part of its state
    run.save(policy, step=1, done=False, objects=objects)
    want = _draws()

    random.seed(2), np.random.seed(2), torch.manual_seed(2)
    _, fresh = _trainer(5)
    assert run.resume(fresh) == 1
    assert _draws() == want
    saved, back = objects["optimizer"].state_dict(), fresh["optimizer"].state_dict()
    for k in saved["state"]:
        assert torch.equal(saved["state"][k]["exp_avg"], back["state"][k]["exp_avg"])
    assert fresh["scheduler"].last_epoch == objects["scheduler"].last_epoch == 1
    assert fresh["ema"].updates == 1
    assert all(torch.equal(a, b) for a, b in zip(objects["ema"].shadow, fresh["ema"].shadow, strict=True))


@pytest.mark.parametrize("writer", ["torch.save", "pickle.dump"])
def test_a_planted_pickle_is_refused_without_running(tmp_path, writer):
    run = _stage(tmp_path)
    policy, objects = _trainer(0)
    run.save(policy, step=1, done=False, objects=objects)
    marker = tmp_path / "marker"
    planted = {"step": 1, "rng": Planted(marker), "objects": {}}
    with open(run.dir / STATE_PT, "wb") as f:
        torch.save(planted, f) if writer == "torch.save" else pickle.dump(planted, f, protocol=2)
    with pytest.raises(ValueError, match=r"trainer_state.pt: refused; it holds objects other than tensors"):
        run.resume(objects)
    assert not marker.exists()
    # the plant is live: an unrestricted unpickler (the weights_only=False this replaced) runs it
    with open(run.dir / STATE_PT, "rb") as f:
        torch.load(f, weights_only=False) if writer == "torch.save" else pickle.load(f)
    assert marker.read_text() == "code ran"


def test_checkpoint_follows_the_umask_and_stale_temporaries_go(tmp_path):
    run = _stage(tmp_path)
    policy, objects = _trainer(0)
    saved = os.umask(0o027)
    try:
        run.save(policy, step=1, done=False, objects=objects)
    finally:
        os.umask(saved)
    for path in (run.dir, run.dir / "policy"):
        assert path.stat().st_mode & 0o777 == 0o750
    for path in [*run.dir.iterdir(), *(run.dir / "policy").iterdir()]:
        if path.is_file():
            assert path.stat().st_mode & 0o777 == 0o640, path
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    for name in (f".bc.tmp-{proc.pid}-abcdefgh", f".bc.old-{proc.pid}", ".bc.tmp-abcdefgh"):  # a killed run's
        (run.root / name / "policy").mkdir(parents=True)
    (run.root / "bc[1]").mkdir()
    assert run.status()["step"] == 1
    assert sorted(os.listdir(run.root)) == ["bc", "bc[1]"]


def test_rewind_drops_a_killed_runs_lines_past_the_checkpoint(tmp_path):
    logger = JsonlLogger(tmp_path / "log.jsonl", enabled=True)
    for stage, step in [("bc", 10), ("warmup", 5), ("warmup", 10), ("warmup", 15), ("warmup", 20)]:
        logger.log(stage, step, {"loss": 1.0})
    with (tmp_path / "log.jsonl").open("a") as f:
        f.write('{"stage": "warmup", "step": 2')  # torn by the kill
    assert logger.rewind("warmup", 10) == 3
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [(r["stage"], r["step"]) for r in rows] == [("bc", 10), ("warmup", 5), ("warmup", 10)]
    assert logger.rewind("warmup", 10) == 0
    assert logger.rewind("warmup", None) == 2  # a stage started afresh keeps none of its old lines
    assert JsonlLogger(tmp_path / "log.jsonl", enabled=False).rewind("bc", None) == 0  # ranks other than 0


# ---- exploding losses (issue 13) --------------------------------------------------------------


def test_loss_watch_flags_non_finite_and_hundredfold_losses():
    from avavla.training.run import LossWatch

    watch = LossWatch()
    for value in (0.1, 0.12, 0.09, 0.11):
        assert watch.check({"loss": value, "grad_norm": 1e9, "lr": 1e-3}) == {}  # only losses are watched
    assert watch.check({"loss": 5.0}) == {}  # 45x its running median: a bump, not an explosion
    flagged = watch.check({"loss": 20.0, "smoothness": float("nan"), "losses/value_loss": 1.0})
    assert flagged == {"loss": "loss=20 is 182x its running median 0.11", "smoothness": "smoothness=nan"}


def test_an_exploding_loss_warns_in_the_log_and_the_progress_bar(tmp_path):
    run = StageRun("warmup", tmp_path, JsonlLogger(tmp_path / "log.jsonl", enabled=True), show_progress=True)
    with run.progress(10) as bar:
        for step, smoothness in enumerate((2.0, 1.5, 2.5, 2.0, 4e6), 1):
            bar.set_postfix(loss="0.1")
            if step < 5:
                run.log(step, {"loss": 0.1, "smoothness": smoothness})
            else:
                with pytest.warns(UserWarning, match="stage 'warmup' step 5: smoothness=4e\\+06 is 2000000x"):
                    run.log(step, {"loss": 0.1, "smoothness": smoothness})
        assert "loss=0.1 WARNING smoothness=4e+06" in bar.postfix
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r.get("warning") for r in rows] == [None] * 4 + ["smoothness=4e+06 is 2000000x its running median 2"]


def test_a_non_finite_gradient_skips_the_step():
    from avavla.training.run import clip_and_step

    w = torch.nn.Parameter(torch.ones(3))
    optimizer = torch.optim.Adam([w], lr=0.1)
    (w * torch.tensor([1.0, float("nan"), 1.0])).sum().backward()
    assert math.isnan(clip_and_step(optimizer, [w], 1.0))
    assert torch.equal(w.detach(), torch.ones(3)) and w.grad is None  # no NaN written, the gradient dropped
    w.sum().backward()
    clip_and_step(optimizer, [w], 1.0)
    assert (w.detach() < 1).all()  # the next finite step trains as usual
