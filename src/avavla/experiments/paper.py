"""The numbers of *Think Less, Act Early*, each with the table it comes from, for the column beside ours.

PAPER[experiment][our row][metric] = Value(number, \\label of the table, the paper's row, its column).
They are LIBERO / CALVIN figures on an A100 with an OpenVLA-OFT backbone; ours are Meta-World on this
machine, so the column is there to compare directions and ratios, not levels. Where the paper has no
row that matches one of ours the cell stays empty. tests/experiments/test_paper.py checks every number
against the .tex table it names.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Value:
    value: float
    table: str  # \label{...} of the table in the paper's LaTeX source
    row: str  # the paper's row name
    column: str  # the paper's column name


def _rows(table: str, column_names: dict[str, str], rows: dict[str, tuple[str, dict[str, float]]]) -> dict:
    """{our row: (paper row, {metric: value})} -> {our row: {metric: Value}}; column_names: metric -> paper column."""
    return {
        ours: {m: Value(v, table, paper_row, column_names[m]) for m, v in values.items()}
        for ours, (paper_row, values) in rows.items()
    }


SR = {"success": "LIBERO SR (%)"}
PAPER: dict[str, dict] = {
    "main": _rows(
        "tab:sota_exps",
        {"success": "Average SR (%), one policy for all 4 suites"},
        {"full": ("Ours", {"success": 98.3})},
    ),
    "latency": {
        **_rows(
            "tab:latency",
            {
                "steps": "LIBERO Avg. Steps",
                "mean_ms": "Mean Latency (ms)",
                "p90_ms": "P90 Latency (ms)",
                "hz": "Throughput (Hz)",
            },
            {
                "no_exit": ("Ours (w/o Early-Exit)", {"steps": 5.0, "mean_ms": 312, "p90_ms": 340, "hz": 3.2}),
                "full": ("Ours (Full)", {"steps": 2.3, "mean_ms": 145, "p90_ms": 189, "hz": 6.9}),
                "cot_full": ("CoT-VLA", {"steps": 8.5, "mean_ms": 892, "p90_ms": 1240, "hz": 1.1}),
            },
        ),
        **_rows(
            "tab:depth",
            {"mean_ms": "Avg. Latency (ms)", "success": "LIBERO SR (%)"},
            {"direct": ("1 (Direct)", {"mean_ms": 89, "success": 94.2})},
        ),
        **_rows(
            "tab:compute_matched_cot",
            {"mean_ms": "Mean Latency (ms)", "success": "Success Rate (%)"},
            {"cot_matched": ("Explicit CoT", {"mean_ms": 143, "success": 78.8})},
        ),
    },
    "ablation": _rows(
        "tab:ablation",
        SR,
        {
            "bc": ("w/o Latent Reasoning", {"success": 95.8}),
            "no_rl": ("w/o RL Denoising", {"success": 96.6}),
            "no_smooth": ("w/o Latent Smoothness", {"success": 96.9}),
            "no_exit": ("w/o Early-Exit", {"success": 98.0}),
            "full": ("Full", {"success": 98.3}),
        },
    ),
    "threshold": _rows(
        "tab:threshold_sweep",
        {"steps": "Avg. Steps", "mean_ms": "Latency (ms)", "success": "Avg. SR (%)"},
        {
            f"tau_{t:.2f}": (f"{t:.2f}", {"steps": s, "mean_ms": ms, "success": sr})
            for t, s, ms, sr in (
                (0.30, 1.5, 108, 96.1),
                (0.40, 1.8, 121, 97.0),
                (0.50, 2.1, 136, 97.8),
                (0.55, 2.3, 145, 98.3),
                (0.65, 2.8, 167, 98.2),
                (0.75, 3.4, 196, 98.2),
                (0.85, 4.1, 234, 98.1),
                (0.95, 4.7, 278, 98.0),
                (1.00, 5.0, 312, 98.0),
            )
        },
    ),
    "depth": _rows(
        "tab:depth",
        {"success": "LIBERO SR (%)", "mean_ms": "Avg. Latency (ms)"},
        {
            **{
                f"depth_{d}": (name, {"success": sr, "mean_ms": ms})
                for d, name, sr, ms in (
                    (1, "1 (Direct)", 94.2, 89),
                    (3, "3", 96.8, 112),
                    (5, "5", 98.0, 156),
                    (7, "7", 98.2, 198),
                    (10, "10", 98.1, 267),
                )
            },
            "adaptive": ("Adaptive (Ours)", {"success": 98.3, "mean_ms": 145}),
        },
    ),
    "capacity": _rows(
        "tab:capacity_control",
        {"success": "LIBERO Avg. SR (%)"},
        {
            "bc": ("OpenVLA-OFT", {"success": 97.1}),
            "bc_latent": ("Controlled BC Latent Module", {"success": 96.6}),
            "full": ("AVA-VLA (Full)", {"success": 98.3}),
        },
    ),
    "matched-latency-cot": _rows(
        "tab:compute_matched_cot",
        {"mean_ms": "Mean Latency (ms)", "success": "Success Rate (%)"},
        {
            "bc": ("Behavior Cloning", {"mean_ms": 92, "success": 91.2}),
            "cot_matched": ("Explicit CoT", {"mean_ms": 143, "success": 78.8}),
            "full": ("AVA-VLA", {"mean_ms": 144, "success": 98.3}),
        },
    ),
    "probes": _rows(
        "tab:latent_probe",
        {"ee_mae_cm": "End-effector MAE", "gripper_acc": "Gripper Acc.", "progress_r2": "Subgoal Progress R^2"},
        {
            "bc": ("w/o Latent Reasoning", {"ee_mae_cm": 2.71, "gripper_acc": 89.1, "progress_r2": 0.58}),
            "no_rl": ("w/o RL Denoising", {"ee_mae_cm": 1.94, "gripper_acc": 92.7, "progress_r2": 0.73}),
            "full": ("AVA-VLA (Full)", {"ee_mae_cm": 1.39, "gripper_acc": 96.2, "progress_r2": 0.84}),
        },
    ),
    "latent-distance": _rows(
        "tab:latent_distance_stats",
        {"mean": "Mean", "median": "Med.", "p95": "P95", "near_zero_pc": "Near-zero"},
        {
            "no_rl": ("w/o RL", {"mean": 0.11, "median": 0.08, "p95": 0.29, "near_zero_pc": 18.40}),
            "full": ("AVA-VLA", {"mean": 0.18, "median": 0.14, "p95": 0.44, "near_zero_pc": 7.20}),
            "no_smooth": ("w/o Smooth.", {"mean": 0.36, "median": 0.28, "p95": 0.91, "near_zero_pc": 2.40}),
        },
    ),
    "robustness": _rows(
        "tab:robustness",
        {"bc": "OpenVLA-OFT", "no_rl": "Ours (w/o RL Denoising)", "full": "Ours (Full)"},
        {
            name: (paper_name, dict(zip(("bc", "no_rl", "full"), values)))
            for name, paper_name, values in (
                ("lighting", "Lighting", (82.3, 85.1, 91.4)),
                ("texture", "Texture", (78.5, 81.2, 88.7)),
                ("camera_pose", "Camera Pose", (75.4, 79.8, 86.3)),
                ("object_mass", "Object Mass", (88.1, 89.4, 93.2)),
                ("joint_friction", "Joint Friction", (85.6, 87.2, 91.8)),
                ("action_noise", "Action Noise", (79.3, 83.5, 89.6)),
                ("observation_delay", "Observation Delay", (72.1, 76.4, 84.2)),
                ("average", "Average", (80.2, 83.2, 89.3)),
            )
        },
    ),
    "seeds": _rows(
        "tab:seeds",
        {"success": "LIBERO Avg. SR (%)", "mean_ms": "Mean Latency (ms)"},
        {
            "seed_0": ("0", {"success": 98.1, "mean_ms": 148}),
            "seed_1": ("1", {"success": 98.3, "mean_ms": 145}),
            "seed_2": ("2", {"success": 98.5, "mean_ms": 143}),
            "mean": ("Mean $\\pm$ Std", {"success": 98.3, "mean_ms": 145.3}),
            "std": ("Mean $\\pm$ Std", {"success": 0.20, "mean_ms": 2.1}),
        },
    ),
    "transfer": _rows(
        "tab:transfer",
        {"spatial": "Spatial SR (%)", "object": "Object SR (%)"},
        {
            "bc": ("OpenVLA-OFT", {"spatial": 61.2, "object": 58.4}),
            "pi0": ("$\\pi_0$", {"spatial": 68.5, "object": 65.1}),
            "full": ("Ours", {"spatial": 74.3, "object": 71.8}),
        },
    ),
}


# Published Meta-World MT50 results under LeRobot's protocol (corner2 camera, 10 episodes per task, success at
# any step): the unweighted mean over the easy / medium / hard / very hard groups, the anchors issue 8 names. They are
# not the paper's numbers (it has no Meta-World table), so they stand as their own rows of `main`'s MT50 table.
PUBLISHED_MT50: tuple[tuple[str, float], ...] = (
    ("Diffusion Policy", 10.5),
    ("TinyVLA", 31.6),
    ("pi0", 50.5),
    ("SmolVLA 2.25B", 68.2),
    ("Evo-1", 80.6),
    ("pi0 + PPO (RLinf)", 85.8),
)


def paper(experiment: str, row: str, metric: str) -> Value | None:
    return PAPER.get(experiment, {}).get(row, {}).get(metric)


# decimals as the paper prints them (milliseconds and the distance statistics print as they are)
FORMATS = {
    "success": "{:.1f}",
    "steps": "{:.1f}",
    "hz": "{:.1f}",
    "gripper_acc": "{:.1f}",
    "near_zero_pc": "{:.2f}",
    "progress_r2": "{:.2f}",
    "ee_mae_cm": "{:.2f}",
    "spatial": "{:.1f}",
    "object": "{:.1f}",
    "bc": "{:.1f}",
    "no_rl": "{:.1f}",
    "full": "{:.1f}",
}


def paper_text(experiment: str, row: str, metric: str) -> str:
    """The paper's value as a table cell ("" when the paper has no matching row)."""
    v = paper(experiment, row, metric)
    if v is None:
        return ""
    if experiment == "seeds" and row == "std":
        return f"{v.value:.2f}" if metric == "success" else f"{v.value:.1f}"
    return FORMATS.get(metric, "{:g}").format(v.value)


def tables_of(experiment: str) -> list[str]:
    """The \\labels the experiment's paper column draws from."""
    return sorted({v.table for metrics in PAPER.get(experiment, {}).values() for v in metrics.values()})


def vs(experiment: str, a: str, b: str, metric: str = "success", unit: str = "") -> str:
    """The paper's comparison of rows a and b: "98.3 vs 95.8" (with its table label)."""
    v = paper(experiment, a, metric)
    return f"{paper_text(experiment, a, metric)} vs {paper_text(experiment, b, metric)}{unit}, {v.table}"
