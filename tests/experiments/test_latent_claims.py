"""Claims of probes and latent-distance on paired per-frame values: an episode-clustered bootstrap, oriented."""

import numpy as np

from avavla.experiments.latents import _distance_claim, _probe_claim, metrics_of, paired_frame_diff


def frames(ee_err, grip_ok, episodes, seed=0):
    rng = np.random.default_rng(seed)
    truth = rng.uniform(0, 1, len(ee_err))
    return {
        "episode": list(episodes),
        "values": {
            "ee_err_cm": list(ee_err),
            "grip_ok": list(grip_ok),
            "prog_sq_err": list(np.asarray(ee_err) * 0.01),  # worse end-effector reads, worse progress too
            "prog_truth": list(truth),
        },
    }


def test_metrics_of_frames():
    f = frames([1.0, 3.0, 2.0], [1, 0, 1], [0, 0, 1])["values"]
    m = metrics_of({k: np.asarray(v) for k, v in f.items()})
    assert m["ee_mae_cm"] == 2.0 and abs(m["gripper_acc"] - 200 / 3) < 1e-9


def mae(values, rows):
    return metrics_of(values, rows)["ee_mae_cm"]


def test_paired_diff_resamples_episodes_and_sees_a_real_gap_only():
    rng = np.random.default_rng(0)
    episodes = np.repeat(np.arange(20), 30)  # 20 held-out episodes of 30 frames
    per_episode = rng.gamma(2.0, 1.0, 20)[episodes]  # errors vary mostly between episodes
    base = frames(per_episode + rng.normal(0, 0.1, 600).clip(-0.5), np.ones(600), episodes)
    better = frames(np.asarray(base["values"]["ee_err_cm"]) - 0.3, np.ones(600), episodes)
    d = paired_frame_diff([base], [better], mae)
    assert abs(d["diff"] + 0.3) < 1e-9 and d["ci95"][1] < 0 and d["n_pairs"] == 20
    noise = frames(np.asarray(base["values"]["ee_err_cm"]) + rng.normal(0, 0.5, 600), np.ones(600), episodes)
    n = paired_frame_diff([base], [noise], mae)
    assert n["ci95"][0] < 0 < n["ci95"][1]  # noise around the same errors: the interval includes 0
    shifted = frames(base["values"]["ee_err_cm"], np.ones(600), episodes + 1)
    assert paired_frame_diff([base], [shifted], mae) is None  # other frames: not paired


def test_probe_claims_orient_lower_error_and_higher_accuracy_as_better():
    rng = np.random.default_rng(1)
    episodes = np.repeat(np.arange(20), 25)
    err = rng.gamma(2.0, 1.0, 500)
    worse = frames(err + 0.5, (rng.uniform(size=500) < 0.7).astype(float), episodes)
    good = frames(err, (rng.uniform(size=500) < 0.95).astype(float), episodes)
    cells = {
        "full": [{"val_episode": good["episode"], "frame_errors": [good["values"]]}],
        "no_rl": [{"val_episode": worse["episode"], "frame_errors": [worse["values"]]}],
    }

    def fig(f):
        return {"depth_read": 0, **metrics_of({k: np.asarray(v) for k, v in f["values"].items()})}

    figures = {"full": fig(good), "no_rl": fig(worse)}
    for metric in ("ee_mae_cm", "gripper_acc", "progress_r2"):
        c = _probe_claim("x", "paper", cells, figures, "full", "no_rl", metric)
        assert c["verdict"] == "holds", (metric, c)
        flipped = _probe_claim("x", "paper", cells, figures, "no_rl", "full", metric)
        assert flipped["verdict"].startswith("does not hold"), (metric, flipped)


def test_distance_claims_read_paired_frames_and_say_not_shown_without_a_gap():
    rng = np.random.default_rng(2)
    episode = np.repeat(np.arange(20), 20).tolist()
    smooth = rng.uniform(0.01, 0.5, (400, 6))
    collapsed = smooth.copy()
    collapsed[rng.uniform(size=400) < 0.3] = 1e-5  # 30% of frames stop moving their latent
    jumpy = smooth * 3.0

    def cell(d):
        return {
            "frame_distance": d.tolist(),
            "frame_episode": episode,
            "mean": float(d.mean()),
            "near_zero_pc": 100.0 * float((d < 1e-3).mean()),
        }

    cells = {"full": [cell(smooth)], "no_rl": [cell(collapsed)], "no_smooth": [cell(jumpy)]}
    assert _distance_claim("x", "p", cells, "full", "no_rl", "near_zero_pc")["verdict"] == "holds"
    assert _distance_claim("x", "p", cells, "full", "no_smooth", "mean")["verdict"] == "holds"
    assert _distance_claim("x", "p", cells, "no_smooth", "full", "mean")["verdict"].startswith("does not hold")
    neither = _distance_claim("x", "p", cells, "full", "no_smooth", "near_zero_pc")  # 0% and 0%
    assert neither["verdict"].startswith("not shown"), neither
