"""`avavla bench serve`: the policy server under concurrent clients, with and without cross-client batching.

`avavla serve` runs as its own process (as deployed: the model in its main thread) and N client
processes (spawned; one websocket each; they import neither torch nor the model) send
observations back to back for a fixed time. The same server is run twice, with --max-batch 1
(each request reasons alone) and --max-batch N (requests that arrive together share one batch
and leave it as they exit). Reports per-request latency as the clients see it (mean, P50, P90),
throughput, the mean batch size and the ratios.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import re
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from avavla.bench.report import emit
from avavla.config import AVAConfig
from avavla.utils.fake import fake_obs


def _client(port: int, seed: int, cfg_dict: dict, ready, go, stop, out) -> None:
    """One robot: connect, warm up, wait for `go`, then infer back to back until `stop`."""
    from avavla.config import AVAConfig
    from avavla.serving.client import PolicyClient

    try:
        obs = fake_obs(AVAConfig.from_dict(cfg_dict), None, seed=seed)
        lat, sizes = [], []
        with PolicyClient(port=port) as client:
            client.infer(obs)
            ready.release()
            go.wait()
            while not stop.is_set():
                t0 = time.perf_counter()
                reply = client.infer(obs)
                lat.append(1e3 * (time.perf_counter() - t0))
                sizes.append(reply["server_timing"]["batch_size"])
        out.put((seed, lat, sizes, None))
    except Exception as e:  # noqa: BLE001 - reported by the parent
        ready.release()
        out.put((seed, [], [], repr(e)))


def _start_server(serve_args: list[str], max_batch: int, max_wait_ms: float) -> tuple[subprocess.Popen, int]:
    cmd = [sys.executable, "-m", "avavla.cli", "serve", *serve_args, "--port", "0", "--max-batch", str(max_batch),
           "--max-wait-ms", str(max_wait_ms)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen = []
    for line in proc.stdout:
        seen.append(line)
        m = re.search(r"listening on ws://[^:]+:(\d+)", line)
        if m:  # keep reading what it prints, so that a full pipe never blocks the server
            threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
            return proc, int(m.group(1))
    proc.wait()
    raise RuntimeError(f"`{shlex.join(cmd)}` exited with {proc.returncode} before listening:\n{''.join(seen[-20:])}")


def _run(cfg: AVAConfig, serve_args: list[str], clients: int, max_batch: int, seconds: float,
         max_wait_ms: float) -> dict:
    server, port = _start_server(serve_args, max_batch, max_wait_ms)
    ctx = mp.get_context("spawn")
    ready, go, stop, out = ctx.Semaphore(0), ctx.Event(), ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=_client, args=(port, c, cfg.to_dict(), ready, go, stop, out), daemon=True)
             for c in range(clients)]
    try:
        for p in procs:
            p.start()
        deadline = time.perf_counter() + 120
        for _ in procs:  # every client connected and warm, or a clear error
            while not ready.acquire(timeout=0.5):
                dead = [p for p in procs if p.exitcode not in (None, 0)]
                if dead or time.perf_counter() > deadline:
                    why = f"exit code {dead[0].exitcode}" if dead else "no connection within 120 s"
                    raise RuntimeError(f"a benchmark client process failed to start ({why})")
        go.set()
        t0 = time.perf_counter()
        time.sleep(seconds)
        stop.set()
        results = [out.get(timeout=120) for _ in procs]
        elapsed = time.perf_counter() - t0
    finally:
        stop.set()
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
        server.terminate()
        server.wait(timeout=30)
    failed = [err for *_, err in results if err]
    if failed:
        raise RuntimeError(f"a client failed: {failed[0]}")
    lat = np.concatenate([np.asarray(x, dtype=np.float64) for _, x, _, _ in results])
    sizes = np.concatenate([np.asarray(x, dtype=np.float64) for _, _, x, _ in results])
    return {"max_batch": max_batch, "requests": int(lat.size), "throughput_hz": float(lat.size / elapsed),
            "mean_ms": float(lat.mean()), "p50_ms": float(np.percentile(lat, 50)),
            "p90_ms": float(np.percentile(lat, 90)), "mean_batch_size": float(sizes.mean())}


def run_benchmark(cfg: AVAConfig, serve_args: list[str], clients: int = 8, seconds: float = 5.0,
                  max_wait_ms: float = 2.0) -> dict:
    alone = _run(cfg, serve_args, clients, 1, seconds, max_wait_ms)
    batched = _run(cfg, serve_args, clients, clients, seconds, max_wait_ms)
    return {"clients": clients, "seconds": seconds, "max_wait_ms": max_wait_ms, "alone": alone, "batched": batched,
            "throughput_ratio": batched["throughput_hz"] / alone["throughput_hz"],
            "p50_latency_ratio": batched["p50_ms"] / alone["p50_ms"],
            "server": {"args": serve_args, "preset": cfg.preset_name, "device": cfg.device}}


def format_report(res: dict, command: str) -> str:
    lines = [f"{res['clients']} client processes, {res['seconds']:.0f} s per configuration",
             f"{'server':<22} {'requests':>9} {'req/s':>8} {'mean ms':>8} {'p50 ms':>8} {'p90 ms':>8} {'batch':>6}"]
    for name, label in (("alone", "max_batch=1"), ("batched", f"max_batch={res['clients']}")):
        r = res[name]
        lines.append(f"{label:<22} {r['requests']:>9} {r['throughput_hz']:>8.1f} {r['mean_ms']:>8.2f} "
                     f"{r['p50_ms']:>8.2f} {r['p90_ms']:>8.2f} {r['mean_batch_size']:>6.2f}")
    lines.append(f"cross-client batching: throughput x{res['throughput_ratio']:.2f}, "
                 f"median latency x{res['p50_latency_ratio']:.2f}")
    lines.append(f"reproduce: {command}")
    return "\n".join(lines)


def cli_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="avavla bench serve", description=__doc__.split("\n")[0])
    ap.add_argument("--policy", help="checkpoint folder (default: a fresh model of --preset)")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=5.0, help="measured time per configuration")
    ap.add_argument("--max-wait-ms", type=float, default=2.0)
    ap.add_argument("--json", help="write every figure to this JSON file")
    args = ap.parse_args(argv)
    if args.clients < 1:
        raise SystemExit(f"--clients={args.clients}: need at least 1")
    if args.policy:
        cfg, serve_args = AVAConfig.load(Path(args.policy) / "config.json"), ["--policy", args.policy]
    else:
        cfg, serve_args = AVAConfig.preset(args.preset), ["--preset", args.preset]
    res = run_benchmark(cfg, serve_args, args.clients, args.seconds, args.max_wait_ms)
    return emit(res, "serve", argv, format_report, args.json)


if __name__ == "__main__":
    sys.exit(cli_main(sys.argv[1:]))
