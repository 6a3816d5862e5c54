"""scripts/perturbation_experts.py: the scripted experts' success under a perturbation (no rendering)."""

import importlib.util
from pathlib import Path

import pytest

pytestmark = pytest.mark.sim

SCRIPT = Path(__file__).parents[2] / "scripts" / "perturbation_experts.py"


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("perturbation_experts", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_expert_succeeds_clean_and_a_heavy_peg_slips(script):
    wins, steps = script.expert_success("peg-insert-side-v3", "clean", 2, 300)
    assert wins == 2 and 0 < steps < 300
    assert script.expert_success("peg-insert-side-v3", "object_mass=5", 2, 300)[0] == 0  # 36x heavier: it slips


def test_table_and_bad_conditions(script, capsys):
    script.main(["--suite", "reach-v3", "--episodes-per-task", "1", "--perturb", "clean", "action_noise=1"])
    out = capsys.readouterr().out
    assert "| clean | 1 |" in out and "| action_noise=1:0 (revision 2) |" in out
    with pytest.raises(ValueError, match="did you mean 'lighting'"):
        script.main(["--suite", "reach-v3", "--perturb", "lightning=1"])
