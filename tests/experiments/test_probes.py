"""The probes' paired intervals: per-frame errors, an episode-clustered bootstrap, claims oriented by metric."""

import numpy as np

from avavla.experiments.latents import _probe_claim, metrics_of, paired_probe_diff


def frames(ee_err, grip_ok, episodes, seed=0):
    rng = np.random.default_rng(seed)
    truth = rng.uniform(0, 1, len(ee_err))
    return {
        "episode": list(episodes),
        "errors": {
            "ee_err_cm": list(ee_err),
            "grip_ok": list(grip_ok),
            "prog_sq_err": list(np.asarray(ee_err) * 0.01),  # worse end-effector reads, worse progress too
            "prog_truth": list(truth),
        },
    }


def test_metrics_of_frames():
    f = frames([1.0, 3.0, 2.0], [1, 0, 1], [0, 0, 1])["errors"]
    m = metrics_of({k: np.asarray(v) for k, v in f.items()})
    assert m["ee_mae_cm"] == 2.0 and abs(m["gripper_acc"] - 200 / 3) < 1e-9


def test_paired_diff_resamples_episodes_and_sees_a_real_gap_only():
    rng = np.random.default_rng(0)
    episodes = np.repeat(np.arange(20), 30)  # 20 held-out episodes of 30 frames
    per_episode = rng.gamma(2.0, 1.0, 20)[episodes]  # errors vary mostly between episodes
    base = frames(per_episode + rng.normal(0, 0.1, 600).clip(-0.5), np.ones(600), episodes)
    better = frames(np.asarray(base["errors"]["ee_err_cm"]) - 0.3, np.ones(600), episodes)
    d = paired_probe_diff([base], [better], "ee_mae_cm")
    assert abs(d["diff"] + 0.3) < 1e-9 and d["ci95"][1] < 0 and d["n_pairs"] == 20
    noise = frames(np.asarray(base["errors"]["ee_err_cm"]) + rng.normal(0, 0.5, 600), np.ones(600), episodes)
    n = paired_probe_diff([base], [noise], "ee_mae_cm")
    assert n["ci95"][0] < 0 < n["ci95"][1]  # noise around the same errors: the interval includes 0
    shifted = frames(base["errors"]["ee_err_cm"], np.ones(600), episodes + 1)
    assert paired_probe_diff([base], [shifted], "ee_mae_cm") is None  # other frames: not paired


def test_probe_claims_orient_lower_error_and_higher_accuracy_as_better():
    rng = np.random.default_rng(1)
    episodes = np.repeat(np.arange(20), 25)
    err = rng.gamma(2.0, 1.0, 500)
    worse = frames(err + 0.5, (rng.uniform(size=500) < 0.7).astype(float), episodes)
    good = frames(err, (rng.uniform(size=500) < 0.95).astype(float), episodes)
    cells = {
        "full": [{"val_episode": good["episode"], "frame_errors": [good["errors"]]}],
        "no_rl": [{"val_episode": worse["episode"], "frame_errors": [worse["errors"]]}],
    }

    def fig(f):
        return {"depth_read": 0, **metrics_of({k: np.asarray(v) for k, v in f["errors"].items()})}

    figures = {"full": fig(good), "no_rl": fig(worse)}
    for metric in ("ee_mae_cm", "gripper_acc", "progress_r2"):
        c = _probe_claim("x", "paper", cells, figures, "full", "no_rl", metric)
        assert c["verdict"] == "holds", (metric, c)
        flipped = _probe_claim("x", "paper", cells, figures, "no_rl", "full", metric)
        assert flipped["verdict"].startswith("does not hold"), (metric, flipped)
