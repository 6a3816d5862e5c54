"""`avavla bench latency`: the paper's latency table, measured side by side in one run.

Batch 1: direct (depth 1), fixed depths 3 / 5 / 10 and adaptive exit, each through the public
`policy.infer` (numpy in, numpy out), beside the explicit chain-of-thought baseline on the same
encoder config (issue 11): `cot_full` writes its whole reasoning, `cot_matched` is truncated to the
adaptive row's latency (its time budget is the median adaptive call so far in this run), `cot_0`
writes none (the encoder and read-out it pays whatever it writes). Batch 32: dynamic batching
against synchronous execution with exit depths spread over 1..10. The configurations are
interleaved call by call so that machine noise hits them alike. With `--policy DIR` the adaptive
row uses the trained gate; a fresh model's gate is uncalibrated, so there the exit depths are
scheduled (`exit_at`) while the gate is still evaluated every iteration, and the JSON says which
(`exit_source`). Likewise `--cot DIR` times a trained CoT decoder up to its own <eos>; a fresh one
writes a scheduled number of tokens, the templated labels' median length (`token_source`).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np
import torch

from avavla.bench.report import emit
from avavla.config import AVAConfig, CoTConfig
from avavla.model.tokenizer import WordTokenizer
from avavla.policy import AVAPolicy, CoTPolicy
from avavla.policy.inputs import check_observation
from avavla.utils.fake import fake_obs

# cot_full_over_adaptive: the paper's latency table, CoT-VLA 892 ms against 145 ms adaptive (6.2x)
TARGETS = {
    "adaptive_over_direct_max": 1.15,
    "iteration_over_encoder_max": 0.25,
    "dynamic_reduction_min": 0.40,
    "cot_full_over_adaptive_min": 6.0,
}
COT_ROWS = ("cot_full", "cot_matched", "cot_0")


def _summary(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {
        "mean_ms": float(a.mean()),
        "p50_ms": float(np.percentile(a, 50)),
        "p90_ms": float(np.percentile(a, 90)),
        "hz": float(1e3 / a.mean()),
    }


def _interleaved(fns: dict, n: int, warmup: int) -> dict[str, list[float]]:
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(n):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(1e3 * (time.perf_counter() - t0))
    return times


def fresh_cot(policy: AVAPolicy, tokens: int | None = None) -> tuple[CoTPolicy, int]:
    """An untrained CoT baseline on `policy`'s encoder and head config, with the vocabulary of the templated
    reasoning labels (synthetic episodes), and the token count to schedule: `tokens`, else their median length."""
    from avavla.data.synthetic import SYNTHETIC_TASKS, synthetic_episode

    texts = [
        t
        for i, task in enumerate(SYNTHETIC_TASKS)
        for t in synthetic_episode(task, 40, seed=i).frames["label.reasoning"]
    ]
    cot = CoTPolicy(CoTConfig.from_ava(policy.config, vocab=WordTokenizer.vocabulary(texts)))
    return cot, tokens if tokens is not None else int(np.median([len(WordTokenizer.split(t)) for t in texts]))


def bench_batch1(
    policy: AVAPolicy,
    n: int,
    warmup: int,
    adaptive_depth: int,
    trained_gate: bool,
    cot: CoTPolicy,
    cot_tokens: int | None = None,
    depths: tuple[int, ...] = (3, 5, 10),
    cot_budget_ms: float | None = None,
) -> dict:
    """cot_tokens: the token count scheduled (an untrained decoder, or a trained one whose evaluation wrote
    that many: on the fake observation it may never write <eos>); None: `cot` runs to its own <eos>.
    depths: the fixed-depth rows beside direct (depth 1), fixed_<d> (the experiments add K_max).
    cot_budget_ms: cot_matched's time budget per call; None: the median adaptive call so far in this run."""
    if cot_budget_ms is not None and not cot_budget_ms > 0:
        raise ValueError(f"cot_budget_ms={cot_budget_ms!r}: give a positive budget in ms, or None")
    cfg = policy.config
    obs = fake_obs(cfg, None)
    policy.reset()
    steps_used: list[int] = []
    adaptive_ms: list[float] = []  # the budget of cot_matched: the median adaptive call so far

    def run(depth: int | None, fused: bool = True):
        def fn():
            cfg.fused_inference = fused
            if depth is None:  # adaptive
                t0 = time.perf_counter()
                policy.set_exit(tau=cfg.tau, min_steps=cfg.min_steps, max_steps=cfg.max_steps)
                if trained_gate:
                    out = policy.infer(obs)
                else:
                    out = _infer_scheduled(policy, obs, adaptive_depth)
                adaptive_ms.append(1e3 * (time.perf_counter() - t0))
                steps_used.append(int(out["reasoning_steps"]))
            else:
                policy.set_exit(tau=2.0, min_steps=depth, max_steps=depth)  # tau > 1: never exits early
                policy.infer(obs)
            cfg.fused_inference = True

        return fn

    validated = check_observation(obs, cfg, batched=False)
    cot_obs, tokens_used = fake_obs(cot.config, None), {k: [] for k in COT_ROWS}
    cot.reset()

    def matched_budget() -> float:
        return cot_budget_ms if cot_budget_ms is not None else float(np.median(adaptive_ms[-n:]))

    def run_cot(row: str):
        def fn():
            scheduled = cot_tokens or 0  # an untrained decoder's <eos> is suppressed until the schedule's count
            budget = {
                "cot_full": dict(tokens=cot_tokens),
                "cot_0": dict(tokens=0),
                "cot_matched": dict(tokens=cot_tokens, ms=matched_budget()),
            }[row]
            cot.set_truncate(**budget, min_tokens=scheduled if row != "cot_0" else 0)
            tokens_used[row].append(int(cot.infer(cot_obs)["reasoning_tokens"]))

        return fn

    # the *_modules rows run the same calls through the nn.Modules (fused_inference=False)
    deepest = max(depths)
    fns = {
        "direct": run(1),
        **{f"fixed_{d}": run(d) for d in depths},
        "adaptive": run(None),
        "direct_modules": run(1, fused=False),
        f"fixed_{deepest}_modules": run(deepest, fused=False),
        "encoder": lambda: _encode_synced(policy, validated),
        **{row: run_cot(row) for row in COT_ROWS},
    }
    with torch.inference_mode():
        times = _interleaved(fns, n, warmup)
    rows = {k: _summary(v) for k, v in times.items()}
    rows["adaptive"]["mean_steps"] = float(np.mean(steps_used[-n:]))
    for row in COT_ROWS:
        rows[row]["mean_steps"] = float(np.mean(tokens_used[row][-n:]))  # tokens written per step
    for d, key in (
        (1, "direct"),
        *((d, f"fixed_{d}") for d in depths),
        (1, "direct_modules"),
        (deepest, f"fixed_{deepest}_modules"),
    ):
        rows[key]["mean_steps"] = float(d)
    # one iteration: the slope from depth 1 to the deepest row (10 by default)
    iteration_ms = (rows[f"fixed_{deepest}"]["p50_ms"] - rows["direct"]["p50_ms"]) / max(deepest - 1, 1)
    modules_ms = (rows[f"fixed_{deepest}_modules"]["p50_ms"] - rows["direct_modules"]["p50_ms"]) / max(deepest - 1, 1)
    written = rows["cot_full"]["mean_steps"]
    cot_info = {
        "ms_per_token": (rows["cot_full"]["p50_ms"] - rows["cot_0"]["p50_ms"]) / max(written, 1.0),
        "tokens_full": written,
        "tokens_matched": rows["cot_matched"]["mean_steps"],
        "matched_budget_ms": matched_budget(),
        "budget_source": "median adaptive call of this run" if cot_budget_ms is None else "given",
        "token_source": "decoder (<eos>)" if cot_tokens is None else f"schedule ({cot_tokens} tokens)",
    }
    return {
        "rows": rows,
        "iteration_ms": iteration_ms,
        "iteration_ms_modules": modules_ms,
        "cot": cot_info,
        "exit_source": "gate" if trained_gate else f"schedule (exit at {adaptive_depth}, gate evaluated)",
    }


def _encode_synced(policy: AVAPolicy, validated: dict) -> None:
    with policy._autocast():
        policy.encode(validated, carried=True)
    if policy.device.type == "cuda":
        torch.cuda.synchronize()


def _infer_scheduled(policy: AVAPolicy, obs: dict, depth: int) -> dict:
    """policy.infer's path with the exit depth forced; the gate still runs every iteration."""
    validated = check_observation(obs, policy.config, batched=False)
    policy._predict(validated, policy.config.n_action_steps, exit_at=torch.full((1,), depth))
    return {"reasoning_steps": policy.last_info["reasoning_steps"][0].item()}


def spread_depths(batch: int, max_depth: int, seed: int = 0) -> np.ndarray:
    """Exit depths spread evenly over 1..max_depth (each depth batch/max_depth times, +-1), shuffled.

    An even spread rather than a random draw: with 32 samples a draw's mean depth wanders by
    +-0.5 around 5.5, and the figure with it.
    """
    depths = 1 + (np.arange(batch) * max_depth) // batch
    return np.random.default_rng(seed).permutation(depths)


def bench_batch32(policy: AVAPolicy, n: int, warmup: int, batch: int, seed: int = 0) -> dict:
    """Per-sample latency (observation in -> that sample's action out) at batch `batch`.

    Dynamic: a sample's action is decoded the moment it exits (paper appendix, Inference
    Optimization). Synchronous: every sample waits for the slowest, then the whole batch decodes.
    Also reports the batch makespan (time until the last action) for both.
    """
    cfg = policy.config
    policy.reset()  # a new stream of observations with another batch size
    obs = check_observation(fake_obs(cfg, batch), cfg, batched=True)
    exit_at = torch.as_tensor(spread_depths(batch, 10, seed))
    sync = torch.cuda.synchronize if policy.device.type == "cuda" else (lambda: None)
    # per-sample latency from the observation (end to end) and from the end of encoding (reasoning
    # stage, the part dynamic batching changes; the encoder pass is the same batch-32 pass in both)
    lat = {f"{m}_{s}": [] for m in ("dynamic", "synchronous") for s in ("e2e", "reasoning")}

    def run(dynamic: bool):
        mode = "dynamic" if dynamic else "synchronous"

        def fn():
            stamps = []  # (rows, time): kept as Python objects so timing adds no tensor op per exit

            def on_exit(rows, z, actions, steps):  # actions decoded: dynamic per exit group, synchronous at the end
                sync()
                stamps.append((rows, time.perf_counter()))

            t0 = time.perf_counter()
            with policy._autocast():
                ctx = policy.encode(obs, carried=True)
                sync()
                t_enc = time.perf_counter()
                policy.model.reason(
                    ctx, 2.0, 1, 10, dynamic=dynamic, exit_at=exit_at, on_exit=on_exit, donate=True
                )  # encoded for this call, as AVAPolicy does
            done_at = sum(len(rows) * t for rows, t in stamps) / sum(len(rows) for rows, _ in stamps)
            lat[f"{mode}_e2e"].append(1e3 * (done_at - t0))
            lat[f"{mode}_reasoning"].append(1e3 * (done_at - t_enc))

        return fn

    with torch.inference_mode():
        makespan = _interleaved({"dynamic": run(True), "synchronous": run(False)}, n, warmup)
    rows = {k: _summary(v[-n:]) for k, v in lat.items()}
    for m in ("dynamic", "synchronous"):
        rows[f"{m}_e2e"]["makespan_mean_ms"] = float(np.mean(makespan[m]))
    # each call gives one mean per-sample latency; the ratio compares the medians over calls (robust
    # to the odd slow call on a shared machine), the means over calls are reported beside it
    red = {
        f"{s}{tag}": 1.0 - rows[f"dynamic_{s}"][key] / rows[f"synchronous_{s}"][key]
        for s in ("e2e", "reasoning")
        for tag, key in (("", "p50_ms"), ("_from_means", "mean_ms"))
    }
    return {
        "batch_size": batch,
        "exit_depths": exit_at.tolist(),
        "exit_depths_mean": float(exit_at.float().mean()),
        "rows": rows,
        "reasoning_latency_reduction": red["reasoning"],
        "e2e_latency_reduction": red["e2e"],
        "reasoning_latency_reduction_from_means": red["reasoning_from_means"],
        "e2e_latency_reduction_from_means": red["e2e_from_means"],
        "makespan_ratio": rows["dynamic_e2e"]["makespan_mean_ms"] / rows["synchronous_e2e"]["makespan_mean_ms"],
    }


def run_benchmark(
    policy: AVAPolicy,
    n: int = 200,
    warmup: int = 20,
    adaptive_depth: int = 2,
    trained_gate: bool = False,
    batch: int = 32,
    cot: CoTPolicy | None = None,
    cot_tokens: int | None = None,
) -> dict:
    """cot: a trained CoT baseline, run to its own <eos> unless cot_tokens schedules a count; None: a fresh one."""
    policy.eval()
    if cot is None:
        cot, cot_tokens = fresh_cot(policy, cot_tokens)
    b1 = bench_batch1(policy, n, warmup, adaptive_depth, trained_gate, cot.eval(), cot_tokens)
    b32 = bench_batch32(policy, max(n // 2, 10), max(warmup // 2, 3), batch)
    r = b1["rows"]
    # ratios of medians: one slow call (a page fault, the OS) moves a mean, not a median
    ratios = {
        "adaptive_over_direct": r["adaptive"]["p50_ms"] / r["direct"]["p50_ms"],
        "iteration_over_encoder": b1["iteration_ms"] / r["encoder"]["p50_ms"],
        **{f"fixed_{d}_over_direct": r[f"fixed_{d}"]["p50_ms"] / r["direct"]["p50_ms"] for d in (3, 5, 10)},
        "dynamic_reduction": b32["reasoning_latency_reduction"],
        "dynamic_reduction_e2e": b32["e2e_latency_reduction"],
        **{f"{row}_over_adaptive": r[row]["p50_ms"] / r["adaptive"]["p50_ms"] for row in COT_ROWS},
    }
    checks = {
        "adaptive_over_direct": ratios["adaptive_over_direct"] <= TARGETS["adaptive_over_direct_max"],
        "iteration_over_encoder": ratios["iteration_over_encoder"] <= TARGETS["iteration_over_encoder_max"],
        "dynamic_reduction": ratios["dynamic_reduction"] >= TARGETS["dynamic_reduction_min"],
        "cot_full_over_adaptive": ratios["cot_full_over_adaptive"] >= TARGETS["cot_full_over_adaptive_min"],
    }
    return {
        "batch1": b1,
        "batch32": b32,
        "ratios": ratios,
        "targets": TARGETS,
        "meets_target": checks,
        "machine": {
            "platform": platform.platform(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "device": policy.config.device,
            "preset": policy.config.preset_name,
        },
    }


class MachineLoad:
    """Load average and this process's CPU time against wall time over the benchmark: a machine busy with
    other jobs makes every figure an upper bound, and the report should say so rather than only "MISSED"."""

    def __init__(self):
        self.wall, self.cpu, self.load = time.perf_counter(), time.process_time(), os.getloadavg()[0]

    @classmethod
    def start(cls) -> MachineLoad:
        return cls()

    def stop(self) -> dict:
        wall, cpu = time.perf_counter() - self.wall, time.process_time() - self.cpu
        return {
            "cores": os.cpu_count() or 1,
            "loadavg_1min_start": self.load,
            "loadavg_1min_end": os.getloadavg()[0],
            "wall_s": wall,
            "cpu_s": cpu,
            "cpu_over_wall": cpu / max(wall, 1e-9),
            "threads": torch.get_num_threads(),
        }


def describe_load(load: dict) -> str:
    peak = max(load["loadavg_1min_start"], load["loadavg_1min_end"])
    busy = peak > load["cores"] - 0.5  # the benchmark itself adds about one to the load average
    verdict = (
        "LOADED: other jobs shared the cores, so the times are upper bounds and a MISSED target may be the machine's"
        if busy
        else "quiet: no other job competed for the cores"
    )
    return (
        f"machine: load average {load['loadavg_1min_start']:.2f} -> {load['loadavg_1min_end']:.2f} on "
        f"{load['cores']} cores; this process used {load['cpu_s']:.1f} s CPU in {load['wall_s']:.1f} s wall "
        f"({load['cpu_over_wall']:.2f} of {load['threads']} threads); {verdict}"
    )


def format_report(res: dict, command: str) -> str:
    lines = [
        "batch 1 (policy.infer, numpy in/out)",
        f"{'mode':<17} {'steps':>6} {'mean ms':>8} {'p50 ms':>8} {'p90 ms':>8} {'Hz':>8} {'p50 x direct':>13}",
    ]
    rows = res["batch1"]["rows"]
    for name in (
        "direct",
        "fixed_3",
        "fixed_5",
        "fixed_10",
        "adaptive",
        "direct_modules",
        "fixed_10_modules",
        *COT_ROWS,
    ):
        r = rows[name]
        lines.append(
            f"{name:<17} {r['mean_steps']:>6.2f} {r['mean_ms']:>8.3f} {r['p50_ms']:>8.3f} {r['p90_ms']:>8.3f} "
            f"{r['hz']:>8.1f} {r['p50_ms'] / rows['direct']['p50_ms']:>13.3f}"
        )
    lines.append(
        f"encoder pass p50 {rows['encoder']['p50_ms']:.3f} ms; one reasoning iteration "
        f"{res['batch1']['iteration_ms']:.3f} ms = {res['ratios']['iteration_over_encoder']:.2f}x encoder"
    )
    lines.append(
        f"the same iteration through the nn.Modules (fused_inference=False): "
        f"{res['batch1']['iteration_ms_modules']:.3f} ms, "
        f"{res['batch1']['iteration_ms_modules'] / res['batch1']['iteration_ms']:.2f}x the fused one"
    )
    lines.append(f"adaptive exit source: {res['batch1']['exit_source']}")
    c, ratios = res["batch1"]["cot"], res["ratios"]
    lines.append(
        f"explicit CoT (steps = tokens; {c['token_source']}): {c['tokens_full']:.1f} tokens per step at "
        f"{c['ms_per_token']:.3f} ms per token; full reasoning p50 {ratios['cot_full_over_adaptive']:.2f}x "
        f"adaptive (paper: 6.2x); truncated to the adaptive latency ({c['matched_budget_ms']:.3f} ms): "
        f"{c['tokens_matched']:.1f} tokens, {ratios['cot_matched_over_adaptive']:.2f}x adaptive"
    )
    b = res["batch32"]
    lines.append(f"\nbatch {b['batch_size']} (exit depths spread evenly over 1..10, mean {b['exit_depths_mean']:.1f})")
    for m in ("dynamic", "synchronous"):
        e2e, rs = b["rows"][f"{m}_e2e"], b["rows"][f"{m}_reasoning"]
        lines.append(
            f"{m:<12} mean per-sample latency (median over calls): end to end {e2e['p50_ms']:.3f} ms, "
            f"reasoning stage {rs['p50_ms']:.3f} ms; batch makespan {e2e['makespan_mean_ms']:.3f} ms"
        )
    lines.append(
        f"dynamic batching cuts mean per-sample latency by {100 * b['reasoning_latency_reduction']:.1f}% in "
        f"the reasoning stage ({100 * b['reasoning_latency_reduction_from_means']:.1f}% from the means over "
        f"calls), {100 * b['e2e_latency_reduction']:.1f}% end to end (makespan x{b['makespan_ratio']:.2f})"
    )
    lines.append("\ntargets: " + ", ".join(f"{k} {'met' if v else 'MISSED'}" for k, v in res["meets_target"].items()))
    if "load" in res["machine"]:
        lines.append(describe_load(res["machine"]["load"]))
    lines.append(f"reproduce: {command}")
    return "\n".join(lines)


def cli_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="avavla bench latency", description=__doc__.split("\n")[0])
    ap.add_argument("--policy", help="checkpoint folder (default: a fresh model of --preset)")
    ap.add_argument("--preset", default="small", help="preset of the fresh model")
    ap.add_argument("--device", default=None, help="cpu / cuda (default: the config's)")
    ap.add_argument("--n", type=int, default=200, help="timed calls per configuration")
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--adaptive-depth", type=int, default=2, help="scheduled exit depth for a fresh model's gate")
    ap.add_argument("--cot", help="a trained CoT baseline's checkpoint (default: a fresh one on the policy's config)")
    ap.add_argument(
        "--cot-tokens",
        type=int,
        help="tokens the CoT writes per call: a fresh decoder's count (default: the labels' median), or, with "
        "--cot, the mean its closed-loop evaluation wrote (a trained decoder on the bench's fake observations "
        "may never write <eos> and would run to its token limit)",
    )
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)")
    ap.add_argument("--json", help="write every figure to this JSON file")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    overrides = {"device": args.device} if args.device else {}
    if args.policy:
        policy = AVAPolicy.from_pretrained(args.policy, **overrides)
    else:
        policy = AVAPolicy(AVAConfig.preset(args.preset, **overrides))
    if isinstance(policy, CoTPolicy):
        raise SystemExit(
            f"avavla bench latency: --policy {args.policy} is a CoT baseline; pass AVA-VLA's checkpoint "
            f"as --policy and the CoT one as --cot"
        )
    cot = CoTPolicy.from_pretrained(args.cot, **overrides) if args.cot else None
    load = MachineLoad.start()
    res = run_benchmark(
        policy,
        args.n,
        args.warmup,
        args.adaptive_depth,
        trained_gate=bool(args.policy),
        cot=cot,
        cot_tokens=args.cot_tokens,
    )
    res["machine"]["load"] = load.stop()
    return emit(res, "latency", argv, format_report, args.json)


if __name__ == "__main__":
    sys.exit(cli_main(sys.argv[1:]))
