"""A blocking client for `avavla serve`: `PolicyClient(host, port).infer(obs) -> dict`.

Needs only numpy, msgpack and websockets, so it can live in a robot's own environment.
"""

from __future__ import annotations

from avavla.serving.wire import pack, unpack


class ServerError(RuntimeError):
    """The server answered with an error frame (bad input, or a failure on its side)."""


class PolicyClient:
    def __init__(self, host: str = "127.0.0.1", port: int = 8000, timeout: float = 30.0):
        from websockets.sync.client import connect

        self._connection = connect(f"ws://{host}:{port}", max_size=None, compression=None, open_timeout=timeout)
        self._ws = self._connection.__enter__()  # websockets wants the connection entered as a context
        self.timeout = timeout
        self.metadata: dict = unpack(self._ws.recv(timeout=timeout))

    def _call(self, msg: dict) -> dict:
        self._ws.send(pack(msg))
        try:
            frame = self._ws.recv(timeout=self.timeout)
        except TimeoutError:
            # the late answer would be read as the next call's: this connection is out of step
            self.close()
            raise TimeoutError(f"no answer within {self.timeout} s; the connection is closed, open a new "
                               "PolicyClient") from None
        if isinstance(frame, str):  # the server's error frame
            raise ServerError(frame)
        return unpack(frame)

    def infer(self, obs: dict) -> dict:
        """One observation (numpy, as for AVAPolicy.infer) -> {"actions", "reasoning_steps", "server_timing"}."""
        return self._call(obs)

    def reset(self) -> None:
        """A new episode: the server forgets this connection's history."""
        self._call({"reset": True})

    def close(self) -> None:
        self._connection.__exit__(None, None, None)

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
