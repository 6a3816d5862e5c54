"""torchrun with 2 CPU processes (gloo): DDP keeps every rank's parameters identical."""

import os
import subprocess
import sys
from pathlib import Path

import torch

from avavla.data import make_synthetic_dataset


def torchrun(script: Path, port: int, *args, timeout: int = 600) -> None:
    """Run `script` on 2 CPU processes (gloo) under torchrun, one torch thread each; fail with its stderr."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", str(port)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    res = subprocess.run([*cmd, str(script), *map(str, args)], capture_output=True, text=True, timeout=timeout, env=env)
    assert res.returncode == 0, res.stderr[-3000:]


def test_two_process_ddp_keeps_ranks_identical(tmp_path):
    data = make_synthetic_dataset(tmp_path / "ds", episodes_per_task=2, image_size=32)
    out = tmp_path / "run"
    torchrun(Path(__file__).with_name("ddp_worker.py"), 29517, data, out)
    ranks = [torch.load(out / f"rank{r}_from_disk.pt") for r in (0, 1)]
    assert ranks[0]["world"] == ranks[1]["world"] == 2
    assert ranks[0]["params"].keys() == ranks[1]["params"].keys()
    assert (out / "bc" / "trainer_state.json").exists() and (out / "warmup" / "trainer_state.json").exists()


def test_ddp_training_step_identical_across_ranks(tmp_path):
    """Each rank trains on its own shard; after the steps, all parameters must match bit for bit."""
    data = make_synthetic_dataset(tmp_path / "ds", episodes_per_task=2, image_size=32)
    script = tmp_path / "step_worker.py"
    script.write_text(STEP_WORKER)
    torchrun(script, 29518, data, tmp_path)
    p0, p1 = (torch.load(tmp_path / f"params{r}.pt") for r in (0, 1))
    init = torch.load(tmp_path / "init0.pt")
    assert all(torch.equal(p0[k], p1[k]) for k in p0), "ranks diverged"
    assert any(not torch.equal(p0[k], init[k]) for k in p0), "training changed nothing"
    b0, b1 = (torch.load(tmp_path / f"batch{r}.pt") for r in (0, 1))
    assert not torch.equal(b0, b1), "ranks must read different shards"


def test_ddp_ppo_target_kl_stops_every_rank_at_the_same_minibatch(tmp_path):
    """Ranks see different rollouts, so their own KL differs; the stop must not (a rank that stops
    while another steps would hang DDP) and the weights must stay identical."""
    script = tmp_path / "ppo_worker.py"
    script.write_text(PPO_WORKER)
    # without the all-reduce of the KL the ranks part ways and DDP hangs: the timeout fails the test
    torchrun(script, 29519, tmp_path, timeout=180)
    (p0, m0), (p1, m1) = (torch.load(tmp_path / f"ppo{r}.pt") for r in (0, 1))
    assert m0["charts/update_stopped_early"] == m1["charts/update_stopped_early"] == 1.0
    assert m0["charts/update_steps"] == m1["charts/update_steps"] >= 1
    assert all(torch.equal(p0[k], p1[k]) for k in p0), "ranks diverged"


def test_ddp_self_imitation_steps_alike_on_every_rank(tmp_path):
    """Self-imitation under DDP: while one rank's replay is empty no rank steps (a rank stepping alone would
    hang DDP's all-reduce); once both hold successes both take every step and their weights stay identical."""
    script = tmp_path / "sil_worker.py"
    script.write_text(SIL_WORKER)
    torchrun(script, 29520, tmp_path, timeout=180)
    (p0, m0), (p1, m1) = (torch.load(tmp_path / f"sil{r}.pt") for r in (0, 1))
    init = torch.load(tmp_path / "sil_init.pt")
    (one_empty0, both0), (one_empty1, both1) = m0, m1
    assert one_empty0["charts/replay_decisions"] == 8 and one_empty1["charts/replay_decisions"] == 0
    assert "losses/self_imitation_loss" not in one_empty0 and "losses/self_imitation_loss" not in one_empty1
    assert "losses/self_imitation_loss" in both0 and "losses/self_imitation_loss" in both1
    assert all(torch.equal(p0[k], p1[k]) for k in p0), "ranks diverged"
    assert any(not torch.equal(p0[k], init[k]) for k in p0), "self-imitation changed nothing"


PPO_WORKER = """
import sys
from pathlib import Path
import torch, torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP
from avavla.config import AVAConfig
from avavla.policy import AVAPolicy
from avavla.training.config import PPOConfig
from avavla.training.ppo import PPOLoss, make_optimizers, ppo_update
from avavla.training.ppo_rollout import Rollout, sample_step
from avavla.training.run import frozen, init_distributed
from avavla.utils.fake import fake_obs

out = Path(sys.argv[1])
d = init_distributed("cpu")
torch.manual_seed(0)
policy = AVAPolicy(AVAConfig.preset("tiny", action_head="gaussian"))
cfg = PPOConfig(reasoning_steps=2, lr_policy=2e-4, epochs=4, minibatch_size=4, rollout_actions="sample", target_kl=0.02)
torch.manual_seed(1 + d.rank)  # each rank its own observations and samples
obs = {k: (torch.as_tensor(v) if k != "task" else v) for k, v in fake_obs(policy.config, 16).items()}
obs["observation.prev_action"] = torch.zeros(16, policy.config.action_dim)
E = policy.config.n_action_steps
policy.eval()
dec = sample_step(policy, obs, cfg.reasoning_steps, cfg.rollout_actions)
reward = -(dec.action[:, :E] - 0.5).pow(2).sum((1, 2))
rollout = Rollout.stack([obs], [dec], [reward], [torch.ones(16, dtype=torch.bool)], [torch.full((16,), E)],
                        obs["task"], torch.zeros(16), cfg)
if d.rank == 1:  # rank 1 alone starts above target_kl (k3 of a 0.245 log-ratio: 0.032), the mean of both below
    rollout.log_prob -= 0.245
with frozen(policy.model.exit_gate):
    optimizers, params = make_optimizers(policy, cfg)
    loss_fn = DDP(PPOLoss(policy, cfg), find_unused_parameters=True)
    policy.train()
    metrics = ppo_update(loss_fn, optimizers, params, rollout, cfg)
torch.save((policy.state_dict(), metrics), out / f"ppo{d.rank}.pt")
dist.barrier()
dist.destroy_process_group()
"""


STEP_WORKER = """
import sys
from pathlib import Path
import torch, torch.distributed as dist
from avavla.data import DemoDataset, load_stats
from avavla.policy import AVAPolicy
from avavla.training.config import TrainConfig
from avavla.training.run import JsonlLogger, StageRun, init_distributed, seed_everything
from avavla.training.supervised import batches, run_supervised

data, out = sys.argv[1], Path(sys.argv[2])
d = init_distributed("cpu")
cfg = TrainConfig.preset_config("tiny").override({"model.image_size": 32, "model.cnn_channels": [8, 16],
                                                   "bc.steps": 5, "bc.ckpt_every": 100})
seed_everything(100 + d.rank)  # different init per rank: DDP must broadcast rank 0's weights
policy = AVAPolicy(cfg.model, stats=load_stats(data))
ds = DemoDataset(data, chunk_size=cfg.model.chunk_size)
run = StageRun("bc", out / "run", JsonlLogger(out / "log.jsonl", d.is_main), d, "cpu", seed=0, show_progress=False)
first = next(batches(ds, 8, run))
torch.save(first["observation.state"], out / f"batch{d.rank}.pt")
seed_everything(100)
init = AVAPolicy(cfg.model, stats=load_stats(data)).state_dict()
if d.is_main:
    torch.save(init, out / "init0.pt")
run_supervised(policy, cfg.bc, run, ds)
torch.save(policy.state_dict(), out / f"params{d.rank}.pt")
dist.barrier()
dist.destroy_process_group()
"""


SIL_WORKER = """
import sys
from pathlib import Path
import torch, torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP
from avavla.config import AVAConfig
from avavla.policy import AVAPolicy
from avavla.training.config import PPOConfig
from avavla.training.ppo import PPOLoss, make_optimizers, self_imitation_update
from avavla.training.run import frozen, init_distributed
from avavla.training.self_imitation import SuccessReplay
from avavla.utils.fake import fake_obs

out = Path(sys.argv[1])
d = init_distributed("cpu")
torch.manual_seed(0)
policy = AVAPolicy(AVAConfig.preset("tiny", action_head="gaussian"))
c = policy.config
if d.rank == 0:
    torch.save(policy.state_dict(), out / "sil_init.pt")
cfg = PPOConfig(advantage="grouped", group_size=2, reasoning_steps=2, minibatch_size=4, lr_policy=1e-3,
                self_imitation_steps=3)


def filled(seed):
    torch.manual_seed(seed)
    replay = SuccessReplay(capacity=100, chunk_size=c.chunk_size)
    obs = fake_obs(c, 8)
    replay.data = {k: torch.as_tensor(v) for k, v in obs.items() if k != "task"}
    replay.data["action"] = torch.rand(8, c.chunk_size, c.action_dim)
    replay.data["action_is_pad"] = torch.zeros(8, c.chunk_size, dtype=torch.bool)
    replay.tasks = list(obs["task"])
    return replay


with frozen(policy.model.exit_gate):
    optimizers, params = make_optimizers(policy, cfg)
    loss_fn = DDP(PPOLoss(policy, cfg), find_unused_parameters=True)
    policy.train()
    mine = filled(1 + d.rank)  # each rank its own successes
    one_empty = self_imitation_update(loss_fn, optimizers, params, mine if d.rank == 0 else SuccessReplay(10, 8), cfg)
    both = self_imitation_update(loss_fn, optimizers, params, mine, cfg)
torch.save((policy.state_dict(), (one_empty, both)), out / f"sil{d.rank}.pt")
dist.barrier()
dist.destroy_process_group()
"""
