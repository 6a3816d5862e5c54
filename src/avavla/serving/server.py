"""`avavla serve`: a websocket policy server robots can call (openpi's protocol, msgpack + numpy).

On connect the server sends one metadata frame (model, cameras, shapes, n_action_steps). Then
each binary frame from the client is an observation dict (the keys `AVAPolicy.infer` takes, one
observation, not a batch) and the answer is {"actions": (chunk, A), "reasoning_steps",
"server_timing": {...}}. A frame {"reset": true} starts a new episode for that connection (its
history is per connection; openpi's client sends no reset, so with it open one connection per
episode). Bad input is answered with a text frame that says what was wrong (openpi's client
raises on text frames) and the connection stays open; the server outlives any client.

Requests from all connections go through one `DynamicBatcher`, so concurrent robots share a
batch and each gets its answer when its own sample exits the reasoning loop.
"""

from __future__ import annotations

import argparse
import asyncio
import shlex
import threading

from avavla.policy import AVAPolicy
from avavla.serving.batcher import ClientState, DynamicBatcher
from avavla.serving.wire import pack, unpack


def metadata(policy: AVAPolicy) -> dict:
    cfg = policy.config
    return {"server": "avavla", "preset": cfg.preset_name, "cameras": list(cfg.cameras),
            "image_shape": [cfg.image_size, cfg.image_size, 3], "state_dim": cfg.state_dim,
            "action_dim": cfg.action_dim, "chunk_size": cfg.chunk_size, "n_action_steps": cfg.n_action_steps,
            "max_reasoning_steps": policy.max_steps, "tau": policy.tau}


class PolicyServer:
    def __init__(self, policy: AVAPolicy, host: str = "127.0.0.1", port: int = 8000, max_batch: int = 32,
                 max_wait_ms: float = 2.0, max_frame_mb: float = 64.0):
        self.policy, self.host, self.port = policy, host, port
        self.max_frame = int(max_frame_mb * 2**20)  # larger frames close the connection (websockets' 1009)
        self.batcher = DynamicBatcher(policy, max_batch=max_batch, max_wait_ms=max_wait_ms)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self.bound_port: int | None = None
        self._ready = threading.Event()

    async def _handle(self, ws) -> None:
        state = ClientState()
        await ws.send(pack(metadata(self.policy)))
        async for frame in ws:
            try:
                msg = unpack(frame) if isinstance(frame, bytes) else None
                if not isinstance(msg, dict):
                    raise ValueError("expected a binary msgpack frame holding a dict "
                                     "(an observation or {'reset': true})")
                if msg.get("reset"):
                    state.reset()
                    await ws.send(pack({"reset": True}))
                    continue
                reply = await asyncio.wrap_future(self.batcher.submit(msg, state))
            except (ValueError, TypeError) as e:  # bad input: say so, keep serving
                reply = f"{type(e).__name__}: {e}"
            except Exception as e:  # noqa: BLE001 - a model failure is reported, the server lives
                reply = f"internal error: {type(e).__name__}: {e}"
            # errors go as a text frame (what openpi's client raises on), answers as binary msgpack
            await ws.send(reply if isinstance(reply, str) else pack(reply))

    async def _serve(self) -> None:
        from websockets.asyncio.server import serve

        self._stop = asyncio.Event()
        self._loop = asyncio.get_running_loop()
        async with serve(self._handle, self.host, self.port, max_size=self.max_frame, compression=None) as server:
            self.bound_port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    def _serve_in_thread(self) -> None:
        try:
            asyncio.run(self._serve())
        finally:
            self._ready.set()  # a failed bind must not leave start() waiting

    def _open_sockets(self, timeout: float | None) -> None:
        """Start the event loop thread and wait until the socket is bound (port 0 picks a free one)."""
        self._thread = threading.Thread(target=self._serve_in_thread, name="avavla-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout=timeout) or self.bound_port is None:
            raise RuntimeError(f"the policy server could not listen on {self.host}:{self.port}")

    def serve_forever(self) -> None:
        """Serve until stop() or Ctrl-C; the model runs in the calling thread (batcher.run), the sockets in another."""
        self._open_sockets(timeout=None)
        print(f"avavla serve: listening on ws://{self.host}:{self.bound_port}", flush=True)
        try:
            self.batcher.run()
        finally:
            self.stop()  # fails what is still queued, so that no connection handler waits forever

    # ------------------------------------------------------------------ in the background (tests, notebooks)
    def start(self) -> PolicyServer:
        """Serve from background threads; returns once the socket is bound.

        The model then runs in a background thread; on CPU, use `avavla serve` (or serve_forever)
        for figures that matter (see DynamicBatcher.run).
        """
        self._open_sockets(timeout=30)
        self.batcher.start()
        return self

    def _shutdown(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout=30)

    def stop(self) -> None:
        self.batcher.stop()
        self._shutdown()

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def cli_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="avavla serve", description=__doc__.split("\n")[0])
    ap.add_argument("--policy", help="checkpoint folder (default: a fresh model of --preset, for trying the protocol)")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--device", default=None, help="cpu / cuda (default: the config's)")
    ap.add_argument("--host", default="127.0.0.1", help="interface to listen on (0.0.0.0: every interface)")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--max-batch", type=int, default=32, help="requests reasoning together at most")
    ap.add_argument("--max-wait-ms", type=float, default=2.0, help="how long a batch waits for more requests")
    args = ap.parse_args(argv)
    overrides = {"device": args.device} if args.device else {}
    if args.policy:
        policy = AVAPolicy.from_pretrained(args.policy, **overrides)
    else:
        from avavla.config import AVAConfig

        policy = AVAPolicy(AVAConfig.preset(args.preset, **overrides))
    server = PolicyServer(policy, args.host, args.port, args.max_batch, args.max_wait_ms)
    print(f"avavla serve {shlex.join(argv)}: Ctrl-C stops", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    return 0
