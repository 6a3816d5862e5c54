"""DrQ random shift and instruction rewording (issue 8)."""

import pytest
import torch

from avavla.envs.instructions import INSTRUCTIONS, heldout_wordings, training_wordings
from avavla.envs.wordings import HELDOUT, WORDINGS
from avavla.training.augment import augment_batch, random_shift, reword


def test_random_shift_moves_each_image_by_at_most_pad():
    img = torch.zeros(16, 12, 12, 3, dtype=torch.uint8)
    img[:, 6, 6] = 255  # one bright pixel in the middle
    out = random_shift(img, 3, torch.Generator().manual_seed(0))
    assert out.shape == img.shape and out.dtype == torch.uint8
    offsets = set()
    for b in range(16):
        ys, xs = torch.nonzero(out[b, :, :, 0], as_tuple=True)
        assert len(ys) == 1
        dy, dx = 6 - int(ys[0]), 6 - int(xs[0])
        assert abs(dy) <= 3 and abs(dx) <= 3
        offsets.add((dy, dx))
    assert len(offsets) > 1, "every image got the same shift"
    assert torch.equal(random_shift(img, 0), img)


def test_random_shift_replicates_edges():
    img = torch.arange(5, dtype=torch.uint8).repeat(5, 1)[None, :, :, None].expand(1, 5, 5, 3).contiguous()
    for seed in range(10):
        out = random_shift(img, 2, torch.Generator().manual_seed(seed))
        assert set(out.unique().tolist()) <= set(range(5))  # only values that were in the image


def test_training_wordings_exclude_the_held_out_ones():
    for task, canonical in INSTRUCTIONS.items():
        train = training_wordings(canonical)
        held = heldout_wordings(task)
        assert canonical in train and len(held) == HELDOUT
        assert not set(train) & set(held)
        assert training_wordings(held[0]) == train  # any wording of the task maps to its task
    assert training_wordings("do a little dance") == ()


def test_reword_draws_training_wordings_and_drops_words():
    canonical = INSTRUCTIONS["drawer-open-v3"]
    g = torch.Generator().manual_seed(0)
    drawn = reword([canonical] * 200, paraphrase=True, word_dropout=0.0, generator=g)
    assert set(drawn) == set(training_wordings(canonical))
    dropped = reword([canonical] * 200, paraphrase=False, word_dropout=0.3, generator=g)
    words = set(canonical.split())
    assert all(d and set(d.split()) <= words for d in dropped)
    assert any(d != canonical for d in dropped)
    assert reword(["unknown words here"], paraphrase=True, word_dropout=0.0) == ["unknown words here"]


def test_augment_batch_leaves_the_input_alone():
    batch = {
        "observation.images.corner2": torch.randint(0, 255, (4, 8, 8, 3), dtype=torch.uint8),
        "observation.state": torch.zeros(4, 4),
        "task": [INSTRUCTIONS["reach-v3"]] * 4,
    }
    before = batch["observation.images.corner2"].clone()
    out = augment_batch(batch, 2, True, 0.0, torch.Generator().manual_seed(1))
    assert torch.equal(batch["observation.images.corner2"], before)
    assert out["observation.state"] is batch["observation.state"]
    assert all(t in WORDINGS["reach-v3"] for t in out["task"])


def test_ema_ramps_up_and_round_trips():
    from avavla.training.supervised import EMA

    p = torch.nn.Parameter(torch.zeros(3))
    ema = EMA([p], 0.99)
    with torch.no_grad():
        p.fill_(1.0)
    for _ in range(50):
        ema.update()
    # ramped decay (1+n)/(10+n) forgets the zero start within 50 updates; a fixed 0.99 would keep 60% of it
    assert 0.9 < float(ema.shadow[0][0]) < 1.0
    other = EMA([torch.nn.Parameter(torch.zeros(3))], 0.99)
    other.load_state_dict(ema.state_dict())
    assert other.updates == 50 and torch.equal(other.shadow[0], ema.shadow[0])
    ema.copy_to_params()
    assert torch.equal(p.detach(), ema.shadow[0])
    assert not EMA([p], 0.0).enabled


def test_ema_averaged_lends_the_average_for_a_block_and_gives_the_trained_weights_back():
    from avavla.training.supervised import EMA

    p = torch.nn.Parameter(torch.zeros(3))
    ema = EMA([p], 0.5)
    with torch.no_grad():
        p.fill_(2.0)
    ema.update()  # the first ramped decay is 1/10: the shadow moves 90% of the way to 2
    with ema.averaged():
        assert torch.allclose(p.detach(), torch.full((3,), 1.8))
    assert torch.equal(p.detach(), torch.full((3,), 2.0))
    with pytest.raises(RuntimeError), ema.averaged():
        raise RuntimeError("a failed save")
    assert torch.equal(p.detach(), torch.full((3,), 2.0))  # restored on an error too
    off = EMA([p], 0.0)
    with off.averaged():
        assert torch.equal(p.detach(), torch.full((3,), 2.0))


def test_stage3_augments_its_supervised_batches_only_when_asked():
    import dataclasses

    from avavla.training.config import TrainConfig
    from avavla.training.pipeline import ppo_augment
    from avavla.utils.fake import fake_obs

    cfg = TrainConfig.preset_config("tiny")
    assert ppo_augment(cfg, 0) is None  # default: batches as stored
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, augment=True))
    cfg = dataclasses.replace(cfg, bc=dataclasses.replace(cfg.bc, augment_shift=4))
    batch = {k: torch.as_tensor(v) if k != "task" else v for k, v in fake_obs(cfg.model, 8, with_action=True).items()}
    out = ppo_augment(cfg, 0)(batch)
    key = next(k for k in batch if k.startswith("observation.images."))
    assert not torch.equal(out[key], batch[key]) and torch.equal(out["action"], batch["action"])
