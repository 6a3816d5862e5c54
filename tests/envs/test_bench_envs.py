import json

import pytest

from avavla.cli import main

pytestmark = pytest.mark.sim


def test_bench_envs_cli_smoke(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "envs", "--steps", "15", "--repeats", "1", "--image-size", "32", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["single_frames_per_s"]["best"] > 0 and result["vector_frames_per_s"]["best"] > 0
    assert "reproduce: avavla bench envs" in capsys.readouterr().out
