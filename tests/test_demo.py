"""Smoke run of the main job: `avavla demo --tiny` collects, trains the four stages, evaluates, reports."""

import json

import pytest

from avavla.cli import main


@pytest.mark.sim
def test_demo_tiny_end_to_end(tmp_path, capsys):
    # --tiny's own sizes (one task, 3 demonstrations, 2 evaluation episodes of 40 steps), as a user runs it
    argv = [
        "demo",
        "--tiny",
        "--out",
        str(tmp_path / "run"),
        "--report",
        str(tmp_path / "report"),
        "--workers",
        "0",
        "--no-progress",
    ]
    assert main(argv) == 0
    captured = capsys.readouterr()
    out = captured.out
    assert "%|" not in captured.err, "--no-progress drew a progress bar"  # tqdm's bar: "40%|####      | 2/5"
    assert "BC only" in out and "AVA-VLA" in out and "reproduce: avavla demo" in out
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    assert report["config"]["tasks"] == "reach-v3" and report["config"]["eval_episodes"] == 2
    assert set(report["eval"]) == {"bc", "full"}
    assert set(report["seconds"]) == {"collect", "bc", "warmup", "ppo", "calibrate", "eval"}
    for stage in ("bc", "warmup", "ppo", "calibrate"):
        assert json.loads((tmp_path / "run" / stage / "trainer_state.json").read_text())["done"]
    assert (tmp_path / "run" / "calibrate" / "calibration.json").exists()
    pytest.importorskip("matplotlib")
    md = (tmp_path / "report" / "report.md").read_text()
    for png in ("curves_bc.png", "curves_ppo.png", "calibration.png", "success.png"):  # curves, tau sweep, BC vs AVA
        assert f"]({png})" in md and (tmp_path / "report" / png).stat().st_size > 1000, png
    import imageio

    (video,) = (tmp_path / "report" / "videos").glob("reach-v3_ep000_*.mp4")  # one per task, linked
    assert f"](videos/{video.name})" in md
    assert imageio.mimread(video, memtest=False)[0].shape == (256, 256, 3)  # however small the policy's images
    # a second run finds every stage done: it trains nothing, so the training log does not grow
    before = (tmp_path / "run" / "log.jsonl").read_text()
    assert main(argv) == 0
    assert (tmp_path / "run" / "log.jsonl").read_text() == before
