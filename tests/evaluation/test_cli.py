import json

import pytest

from avavla.cli import main

pytestmark = pytest.mark.sim


def test_eval_cli_smoke(tmp_path, capsys):
    rc = main(["eval", "--policy", "random", "--suite", "reach", "--episodes-per-task", "2", "--max-steps", "10",
               "--image-size", "32", "--sync", "--no-progress", "--perturb", "lighting=1", "--out", str(tmp_path)])
    assert rc == 0
    info = json.loads((tmp_path / "eval_info.json").read_text())
    assert info["per_task"]["reach-v3"]["n_episodes"] == 2
    assert info["config"]["env"]["perturbations"]
    assert "reproduce: avavla eval" in capsys.readouterr().err
