"""What the latent states hold: `probes` (tab:latent_probe) and `latent-distance` (tab:latent_distance_stats).

Both read z_0..z_K of dataset frames (measure.latent_trace: the inference update, mean u, no exit),
with the frames' hindsight labels (data/labels.py): end-effector position, gripper state, progress
and task phase. Probes are fitted on the run's training episodes and scored on its held-out ones.
"""

from __future__ import annotations

import numpy as np

from avavla.data.features import PHASES
from avavla.experiments.measure import latent_trace
from avavla.experiments.paper import vs
from avavla.experiments.plots import distance_trace, per_depth
from avavla.experiments.runner import Result
from avavla.experiments.tables import claim, finish, fmt, markdown, paper_col, value_claim

RIDGE = 1.0  # L2 weight of every probe, on standardised features
NEAR_ZERO = 1e-3  # the paper's near-zero threshold on ||z_{k+1} - z_k||^2
TRANSITION_WINDOW = 2  # frames either side of a phase change that count as "at the transition"
PEAK_RATIO = 1.2  # "peaks": the distance near phase changes at least this many times the mean elsewhere
PROBED = {"bc": ("BC (no latent reasoning)", 1), "no_rl": ("w/o RL denoising", None), "full": ("AVA-VLA (full)", None)}


# ---------------------------------------------------------------------------- probes
def ridge_fit(x: np.ndarray, y: np.ndarray, lam: float = RIDGE):
    """A linear probe y ~ x W + b by ridge regression on standardised x; returns predict(x)."""
    mu, sd = x.mean(0), x.std(0) + 1e-6
    xs = np.c_[(x - mu) / sd, np.ones(len(x))]  # (N, D+1)
    reg = lam * np.eye(xs.shape[1])
    reg[-1, -1] = 0.0  # the bias is not shrunk
    w = np.linalg.solve(xs.T @ xs + reg, xs.T @ y)
    return lambda q: np.c_[(q - mu) / sd, np.ones(len(q))] @ w


def probe_errors(z_train: np.ndarray, z_val: np.ndarray, train: dict, val: dict) -> dict:
    """Per held-out frame, the errors of linear probes from z (N, Dz): end-effector absolute error (cm, mean over
    xyz), gripper state right or wrong, squared progress error; with the progress truth (R^2's denominator)."""
    ee = ridge_fit(z_train, train["label.ee_pos"])(z_val)  # (N, 3)
    grip = ridge_fit(z_train, train["label.gripper_closed"].astype(float))(z_val) > 0.5
    prog = ridge_fit(z_train, train["label.progress"])(z_val)
    return {
        "ee_err_cm": 100.0 * np.abs(ee - val["label.ee_pos"]).mean(1),
        "grip_ok": (grip == val["label.gripper_closed"].astype(bool)).astype(np.float64),
        "prog_sq_err": (prog - val["label.progress"]) ** 2,
        "prog_truth": np.asarray(val["label.progress"], np.float64),
    }


def metrics_of(errors: dict, rows: np.ndarray | slice = slice(None)) -> dict:
    """End-effector MAE (cm), gripper accuracy (%) and progress R^2 of probe_errors' frames `rows`."""
    truth = errors["prog_truth"][rows]
    return {
        "ee_mae_cm": float(np.mean(errors["ee_err_cm"][rows])),
        "gripper_acc": 100.0 * float(np.mean(errors["grip_ok"][rows])),
        "progress_r2": float(
            1.0 - np.sum(errors["prog_sq_err"][rows]) / max(np.sum((truth - truth.mean()) ** 2), 1e-12)
        ),
    }


def paired_frame_diff(a: list[dict], b: list[dict], stat, n_boot: int = 2000, seed: int = 0) -> dict | None:
    """b - a of stat(values, rows) over the same held-out frames (a and b: per-seed {"episode": (N,), "values":
    {name: (N, ...)}}), with a 95% bootstrap interval that resamples whole held-out episodes (frames of one
    episode are correlated) independently per seed, the difference averaged over seeds. None when the frames
    differ."""
    rng = np.random.default_rng(seed)
    point, draws, episodes = [], np.zeros(n_boot), 0
    for fa, fb in zip(a, b, strict=True):
        ep = np.asarray(fa["episode"])
        if not np.array_equal(ep, np.asarray(fb["episode"])):
            return None
        va, vb = ({k: np.asarray(v) for k, v in f["values"].items()} for f in (fa, fb))
        everything = np.arange(len(ep))
        point.append(stat(vb, everything) - stat(va, everything))
        ids = np.unique(ep)
        rows_of = [np.flatnonzero(ep == i) for i in ids]
        episodes += len(ids)
        for j in range(n_boot):
            rows = np.concatenate([rows_of[i] for i in rng.integers(0, len(ids), len(ids))])
            draws[j] += stat(vb, rows) - stat(va, rows)
    draws /= len(a)
    lo, hi = np.percentile(draws, [2.5, 97.5])
    return {"diff": float(np.mean(point)), "ci95": [float(lo), float(hi)], "n_pairs": episodes}


def chance(train: dict, val: dict) -> dict:
    """The probes' floor: the training mean / majority class for every held-out frame."""
    majority = train["label.gripper_closed"].astype(bool).mean() >= 0.5
    truth = val["label.progress"]
    return {
        "ee_mae_cm": 100.0 * float(np.abs(train["label.ee_pos"].mean(0) - val["label.ee_pos"]).mean()),
        "gripper_acc": 100.0 * float((val["label.gripper_closed"].astype(bool) == majority).mean()),
        "progress_r2": float(
            1.0
            - np.sum((truth - train["label.progress"].mean()) ** 2) / max(np.sum((truth - truth.mean()) ** 2), 1e-12)
        ),
    }


def _probe_cell(ctx, recipe: str, seed: int) -> dict:
    def compute(folder):
        train, val = latent_trace(ctx, recipe, seed, "train"), latent_trace(ctx, recipe, seed, "val")
        errors = [probe_errors(train["z"][:, k], val["z"][:, k], train, val) for k in range(train["z"].shape[1])]
        return {
            "per_depth": [metrics_of(e) for e in errors],
            "frame_errors": [{k: v.tolist() for k, v in e.items()} for e in errors],  # for paired intervals
            "val_episode": val["episode_index"].tolist(),
            "chance": chance(train, val),
            "n_train": len(train["z"]),
            "n_val": len(val["z"]),
            "val_episodes": int(len(np.unique(val["episode_index"]))),
        }

    key = {"checkpoint": ctx.checkpoint(recipe, seed).key, "frames": ctx.scale.frames, "ridge": RIDGE, "per_frame": 1}
    return ctx.cell("probe", key, compute)


def _frames_at(cells: list[dict], depth: int) -> list[dict]:
    return [{"episode": c["val_episode"], "values": c["frame_errors"][depth]} for c in cells]


# what "better" means for each probe: the sign of (better - worse) a claim expects
BETTER = {"ee_mae_cm": -1.0, "gripper_acc": 1.0, "progress_r2": 1.0}
UNITS = {"ee_mae_cm": (" cm", ".2f"), "gripper_acc": (" points", ".1f"), "progress_r2": ("", ".3f")}


def _probe_claim(text: str, paper: str, cells: dict, figures: dict, better: str, worse: str, metric: str) -> dict:
    """The paper's claim that `better`'s latent reads `metric` better than `worse`'s, on a paired interval."""
    diff = paired_frame_diff(
        _frames_at(cells[worse], figures[worse]["depth_read"]),
        _frames_at(cells[better], figures[better]["depth_read"]),
        lambda errors, rows: metrics_of(errors, rows)[metric],
    )
    unit, spec = UNITS[metric]
    ours = f"{figures[better][metric]:{spec}} vs {figures[worse][metric]:{spec}}{unit}"
    if diff is None:
        return claim(text, paper, None, ours=ours + " (different frames: not paired)")
    sign = BETTER[metric]  # oriented so that > 0 means `better` is better, as claim() expects
    lo, hi = sorted(sign * x for x in diff["ci95"])
    oriented = {**diff, "diff": sign * diff["diff"], "ci95": [lo, hi]}
    ours += f", better by {oriented['diff']:+{spec}} ({lo:+{spec}} to {hi:+{spec}}){unit}"
    return claim(text, paper, oriented, expect="higher", ours=ours)


def probes(ctx) -> Result:
    """Linear probes from frozen z (per depth) to end-effector position, gripper state and progress."""
    metrics = ("ee_mae_cm", "gripper_acc", "progress_r2")
    cells = {key: [_probe_cell(ctx, key, s) for s in ctx.seeds] for key in PROBED}
    figures, table, panels = {}, [], {m: {} for m in metrics}
    for key, (label, read_depth) in PROBED.items():
        depths = len(cells[key][0]["per_depth"])
        curve = {
            m: [float(np.mean([c["per_depth"][k][m] for c in cells[key]])) for k in range(depths)] for m in metrics
        }
        k = read_depth if read_depth is not None else depths - 1
        at = {m: curve[m][k] for m in metrics}
        figures[key] = {"depth_read": k, **at, "per_depth": curve}
        table.append(
            [
                label,
                f"z_{k}",
                fmt(at["ee_mae_cm"]),
                fmt(at["gripper_acc"], ".1f"),
                fmt(at["progress_r2"]),
                *(paper_col("probes", key, m) for m in metrics),
            ]
        )
        for m in metrics:
            panels[m][label] = curve[m]
    floor = {m: float(np.mean([c["chance"][m] for c in cells["full"]])) for m in metrics}
    figures["chance"] = floor
    table.append(
        [
            "chance (training mean / majority class)",
            "-",
            fmt(floor["ee_mae_cm"]),
            fmt(floor["gripper_acc"], ".1f"),
            fmt(floor["progress_r2"]),
            "",
            "",
            "",
        ]
    )
    claims = [
        _probe_claim(
            "RL denoising makes the latent more readable: lower end-effector MAE than w/o RL",
            vs("probes", "full", "no_rl", "ee_mae_cm", " cm"),
            cells,
            figures,
            "full",
            "no_rl",
            "ee_mae_cm",
        ),
        _probe_claim(
            "... higher progress R^2 than w/o RL",
            vs("probes", "full", "no_rl", "progress_r2"),
            cells,
            figures,
            "full",
            "no_rl",
            "progress_r2",
        ),
    ]
    for m, what in (("ee_mae_cm", "end-effector MAE"), ("gripper_acc", "gripper accuracy"), ("progress_r2", "R^2")):
        claims.append(
            _probe_claim(
                f"the full latent beats BC's: {what}", vs("probes", "full", "bc", m), cells, figures, "full", "bc", m
            )
        )
    c0 = cells["full"][0]
    head = [
        "latent",
        "depth read",
        "end-effector MAE (cm)",
        "gripper accuracy (%)",
        "progress R^2",
        "paper MAE (cm)",
        "paper gripper (%)",
        "paper R^2",
    ]
    notes = [
        f"ridge probes (L2 {RIDGE} on standardised z) fitted on {c0['n_train']} frames of the training episodes, "
        f"scored on {c0['n_val']} frames of {c0['val_episodes']} held-out episodes (seed {ctx.seeds[0]}); means "
        "over seeds",
        "claims compare the same held-out frames; their 95% intervals resample whole held-out episodes (2,000 "
        "bootstrap draws), since frames of one episode are correlated",
        "BC is read at z_1, the depth it acts at; latent variants at z_K; the plot has every depth",
        "labels are hindsight labels from the privileged state (data/labels.py); the policy never saw them",
    ]
    plots = [
        per_depth(
            ctx,
            "probes_per_depth",
            {
                "end-effector MAE (cm)": panels["ee_mae_cm"],
                "gripper accuracy (%)": panels["gripper_acc"],
                "progress R^2": panels["progress_r2"],
            },
        )
    ]
    return finish(figures, markdown(head, table), claims, notes, plots, "probes")


# ---------------------------------------------------------------------------- distances
def distance_stats(z: np.ndarray) -> dict:
    """Statistics of ||z_{k+1} - z_k||^2 over every frame and iteration of z (N, K+1, Dz)."""
    d = np.sum(np.diff(z, axis=1) ** 2, axis=-1)  # (N, K)
    return {
        "mean": float(d.mean()),
        "median": float(np.median(d)),
        "p95": float(np.percentile(d, 95)),
        "near_zero_pc": 100.0 * float((d < NEAR_ZERO).mean()),
        "mean_per_unit": float(d.mean() / z.shape[-1]),
        "n": int(d.size),
    }


def transition_ratio(per_frame: np.ndarray, phase: np.ndarray, episode: np.ndarray) -> tuple[float | None, list]:
    """Mean per-frame distance within TRANSITION_WINDOW frames of a phase change over the mean elsewhere."""
    near = np.zeros(len(phase), bool)
    changes = []
    for ep in np.unique(episode):
        idx = np.nonzero(episode == ep)[0]
        for j in idx[1:][np.diff(phase[idx]) != 0]:
            changes.append(int(j))
            near[max(idx[0], j - TRANSITION_WINDOW) : min(idx[-1], j + TRANSITION_WINDOW) + 1] = True
    if not near.any() or near.all():
        return None, changes
    return float(per_frame[near].mean() / max(per_frame[~near].mean(), 1e-12)), changes


def _distance_cell(ctx, recipe: str, seed: int) -> dict:
    def compute(folder):
        t = latent_trace(ctx, recipe, seed, "val")
        steps = np.sum(np.diff(t["z"], axis=1) ** 2, axis=-1)  # (N, K) ||z_(k+1) - z_k||^2
        per_frame = steps.mean(1)  # (N,) mean over iterations
        ratio, _ = transition_ratio(per_frame, t["label.phase"], t["episode_index"])
        eps, counts = np.unique(t["episode_index"], return_counts=True)
        ep = eps[np.argmax(counts)]  # the longest held-out episode, for the plot
        rows = t["episode_index"] == ep
        _, changes = transition_ratio(per_frame[rows], t["label.phase"][rows], t["episode_index"][rows])
        frame = t["frame_index"][rows]
        return {
            **distance_stats(t["z"]),
            "frame_distance": steps.tolist(),  # for paired intervals
            "frame_episode": t["episode_index"].tolist(),
            "transition_ratio": ratio,
            "episode": {
                "episode": int(ep),
                "frame": frame.tolist(),
                "distance": per_frame[rows].tolist(),
                "transitions": frame[changes].tolist(),
            },
        }

    key = {"checkpoint": ctx.checkpoint(recipe, seed).key, "frames": ctx.scale.frames, "per_frame": 1}
    return ctx.cell("latent_distance", key, compute)


def _distance_claim(text: str, paper: str, cells: dict, lower: str, higher: str, stat: str) -> dict:
    """The paper's claim that `lower`'s latent has the smaller `stat` ("mean" distance or "near_zero_pc" share)
    than `higher`'s, on the same held-out frames with an episode-clustered 95% interval."""

    def value(v, rows):
        d = v["d"][rows]
        return float(d.mean()) if stat == "mean" else 100.0 * float((d < NEAR_ZERO).mean())

    frames = {
        k: [{"episode": c["frame_episode"], "values": {"d": c["frame_distance"]}} for c in cells[k]] for k in cells
    }
    diff = paired_frame_diff(frames[lower], frames[higher], value)  # higher - lower: > 0 when the claim holds
    a, b = (float(np.mean([c[stat] for c in cells[k]])) for k in (lower, higher))
    unit, spec = ("%", ".1f") if stat == "near_zero_pc" else ("", ".4g")
    ours = f"{a:{spec}}{unit} vs {b:{spec}}{unit}"
    if diff is not None:
        ours += f", lower by {diff['diff']:{spec}} ({diff['ci95'][0]:{spec}} to {diff['ci95'][1]:{spec}})"
    return claim(text, paper, diff, expect="higher", ours=ours)


def latent_distance(ctx) -> Result:
    """||z_{k+1} - z_k||^2 statistics for w/o RL, w/o smoothness and full; peaks against phase changes."""
    variants = {"no_rl": "w/o RL denoising", "full": "AVA-VLA (full)", "no_smooth": "w/o latent smoothness"}
    cells = {k: [_distance_cell(ctx, k, s) for s in ctx.seeds] for k in variants}
    keys = ("mean", "median", "p95", "near_zero_pc", "mean_per_unit", "transition_ratio")
    figures, table = {}, []
    for k, label in variants.items():
        vals = [c["transition_ratio"] for c in cells[k] if c["transition_ratio"] is not None]
        figures[k] = {key: float(np.mean([c[key] for c in cells[k]])) for key in keys if key != "transition_ratio"}
        figures[k]["transition_ratio"] = float(np.mean(vals)) if vals else None
        f = figures[k]
        table.append(
            [
                label,
                fmt(f["mean"], ".4g"),
                fmt(f["median"], ".4g"),
                fmt(f["p95"], ".4g"),
                fmt(f["near_zero_pc"], ".1f"),
                fmt(f["mean_per_unit"], ".3g"),
                fmt(f["transition_ratio"]),
                *(paper_col("latent-distance", k, m) for m in ("mean", "median", "p95", "near_zero_pc")),
            ]
        )
    f = figures
    claims = [
        _distance_claim(
            "RL lowers the near-zero share against w/o RL (no latent collapse)",
            vs("latent-distance", "full", "no_rl", "near_zero_pc", " %"),
            cells,
            "full",
            "no_rl",
            "near_zero_pc",
        ),
        _distance_claim(
            "smoothness avoids large latent jumps: mean below w/o smoothness",
            vs("latent-distance", "full", "no_smooth", "mean"),
            cells,
            "full",
            "no_smooth",
            "mean",
        ),
    ]
    if f["full"]["transition_ratio"] is not None:
        claims.append(
            value_claim(
                f"distance peaks near phase transitions: >= {PEAK_RATIO}x the mean elsewhere",
                "qualitative (appendix, latent-state diagnostics)",
                f"{f['full']['transition_ratio']:.2f}x",
                f["full"]["transition_ratio"] >= PEAK_RATIO,
            )
        )
    head = [
        "variant",
        "mean",
        "median",
        "P95",
        "near-zero % (< 1e-3)",
        "mean per unit",
        "near phase change / elsewhere",
        "paper mean",
        "paper med.",
        "paper P95",
        "paper near-zero %",
    ]
    n = cells["full"][0]["n"]
    notes = [
        f"||z_(k+1) - z_k||^2 summed over the latent's units, over every reasoning iteration k of {n} held-out "
        "frame-iterations (mean u, K_max iterations); 'mean per unit' divides by the latent width (the "
        "training smoothness term's scale); the paper's latent is 1024 wide, ours 32 (tiny) or 128 (small), so "
        "compare ratios between rows",
        f"phase changes: the dataset's label.phase; 'near' = within {TRANSITION_WINDOW} frames",
        "claims compare the same held-out frames; their 95% intervals resample whole held-out episodes (2,000 "
        "bootstrap draws)",
        f"phases: {', '.join(PHASES)}",
    ]
    plot_eps = {variants[k]: cells[k][0]["episode"] for k in variants}
    plots = [distance_trace(ctx, "distance_vs_phase", plot_eps)]
    return finish(figures, markdown(head, table), claims, notes, plots, "latent-distance")
