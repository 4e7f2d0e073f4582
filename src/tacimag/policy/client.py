"""The client of ``tacimag serve``: :class:`RemotePolicy`, with ``PolicyRunner``'s API.

A robot loop switches from the in-process runner to a policy server by one line::

    policy = PolicyRunner.load("runs/pih/ff_imag/seed0")        # in process
    policy = RemotePolicy("ws://127.0.0.1:8765")                 # or over the network
    policy.reset()
    action = policy.act(obs)     # (A,) float32, one control step

Every ``act`` is one round trip: the server keeps this connection's
observation history and action queue, so the actions are those a
``PolicyRunner`` with the same seed gives. Before sending, the client keeps
only the keys the run reads (``info["observation"]``; a real tactile sensor's
keys are dropped for ``*_imag`` and ``vision`` runs) and turns float arrays
into float32; everything else (shapes, dtypes, NaN) the server checks.
"""

from __future__ import annotations

import os

import numpy as np

from tacimag.policy.protocol import PROTOCOL_VERSION, pack, unpack
from tacimag.policy.server import TOKEN_ENV


class PolicyServerError(RuntimeError):
    """The server refused a request or closed the connection; ``str()`` says why."""


class RemotePolicy:
    """A policy served by ``tacimag serve``; see the module docstring.

    url: ``ws://host:port``. seed: the sampler's seed, as ``PolicyRunner``'s
    (``reset(seed)`` changes it). token: the server's token (default: the
    ``TACIMAG_TOKEN`` environment variable, if set). timeout: seconds to wait
    for the connection and for each reply.
    """

    def __init__(self, url: str = "ws://127.0.0.1:8765", seed: int = 0,
                 token: str | None = None, timeout: float = 30.0):
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        token = token if token is not None else os.environ.get(TOKEN_ENV)
        headers = {"Authorization": f"Bearer {token}"} if token else None
        self.url, self.timeout = url, timeout
        try:
            # entered by hand: the connection lives as long as this object, not a block
            self._opened = connect(url, additional_headers=headers, compression=None,
                                   max_size=None, open_timeout=timeout,
                                   close_timeout=min(timeout, 5.0))
            self._connection = self._opened.__enter__()
        except InvalidStatus as exc:
            status = exc.response.status_code
            hint = " (wrong or missing token)" if status == 401 else ""
            raise PolicyServerError(f"{url} refused the connection: HTTP {status}{hint}") from None
        except OSError as exc:
            raise PolicyServerError(f"cannot connect to {url}: {exc.strerror or exc}") from None
        self.info = self.request("info")
        self.keys = tuple(self.info["observation"])
        self.seed = seed
        self.last_chunk: np.ndarray | None = None  # (k, A): the action acted on and those queued
        # a server started --with-uncertainty: the imagination summary at the last query
        self.last_uncertainty: dict | None = None
        self.reset(seed)

    def request(self, kind: str, **fields) -> dict:
        """Send one request, return its reply (PolicyServerError for an ``error`` reply)."""
        from websockets.exceptions import ConnectionClosed

        frame = pack({"version": PROTOCOL_VERSION, "kind": kind, **fields})
        limit = getattr(self, "info", {}).get("max_frame_bytes")
        if limit is not None and len(frame) > limit:
            raise PolicyServerError(f"{kind}: a {len(frame)}-byte frame exceeds the server's "
                                    f"limit of {limit} bytes")
        try:
            self._connection.send(frame)
            reply = self._connection.recv(timeout=self.timeout)
        except ConnectionClosed as exc:
            reason = f": {exc.rcvd.reason}" if exc.rcvd and exc.rcvd.reason else ""
            code = f" ({exc.rcvd.code})" if exc.rcvd else ""
            raise PolicyServerError(f"{self.url} closed the connection{code}{reason}") from None
        except TimeoutError:
            raise PolicyServerError(f"{kind}: no reply from {self.url} within "
                                    f"{self.timeout} s") from None
        message = unpack(reply) if isinstance(reply, bytes) else {"error": "a text reply"}
        if "error" in message:
            raise PolicyServerError(f"{self.url}: {message['error']}")
        return message

    def reset(self, seed: int | None = None) -> None:
        """A new episode: the server empties this session's history and queue."""
        self.seed = self.request("reset", seed=seed)["seed"]
        self.last_chunk = None
        self.last_uncertainty = None

    def act(self, obs: dict) -> np.ndarray:
        """One control step: ``obs`` (the contract's keys, per step) -> (A,) float32 action."""
        sent = {}
        for key in self.keys:
            if key in obs:
                value = np.asarray(obs[key])
                sent[key] = value.astype(np.float32) if value.dtype.kind == "f" else value
        reply = self.request("act", obs=sent)
        self.last_chunk = reply["chunk"]
        self.last_uncertainty = reply.get("imagination")
        return reply["action"]

    def close(self) -> None:
        self._opened.__exit__(None, None, None)

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
