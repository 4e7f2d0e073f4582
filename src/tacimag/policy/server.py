"""``tacimag serve``: a trained policy behind a websocket, for a robot's control loop.

The policy (and, for ``*_imag`` runs, its frozen imagination model) is loaded
once and shared; every connection is one client *session* with its own
:class:`~tacimag.policy.deploy.PolicyRunner` (observation history, action
queue, sampler generator), so a session's actions are those an in-process
runner with the same seed gives for the same observations. Model queries of
different sessions take turns (one lock); steps that only pop a queued action
never wait for another session's query.

Every request is checked before anything reaches the model: the frame's size
(websockets' ``max_size``: a larger frame closes that connection with code
1009, "message too big"), its msgpack encoding, the version, kind and fields,
and each observation array's key, dtype, shape and finiteness against the
run's contract (:func:`observation_spec`). A refused request gets one-line
an ``error`` reply and leaves the session as it was; other sessions never notice.
The wire format is :mod:`tacimag.policy.protocol`.

Access: the server binds 127.0.0.1 unless told otherwise. With a token every
connection must present it in its opening handshake (``Authorization: Bearer
TOKEN``; compared in constant time), else HTTP 401; binding any other address
without a token is refused.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import math
import threading
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path

import numpy as np

from tacimag.policy.deploy import PolicyRunner, check_uncertainty_samples
from tacimag.policy.model import DiffusionPolicy
from tacimag.policy.protocol import (
    PROTOCOL_VERSION,
    ArraySpec,
    ProtocolError,
    check_observation,
    check_request,
    check_seed,
    pack,
    unpack,
)

log = logging.getLogger("tacimag.serve")
# websockets' own log: a peer that never completes the opening handshake (a port
# scanner, garbage bytes) is no server error, so only its critical lines show
_websockets_log = logging.getLogger("tacimag.serve.websockets")
_websockets_log.setLevel(logging.CRITICAL)
_websockets_log.propagate = False

TOKEN_ENV = "TACIMAG_TOKEN"
DEFAULT_PORT = 8765
# proprioception keys of the observation contract (DESIGN.md): shape, unit
STATE_CONTRACT = {"ee_pos": ((3,), "metres"),
                  "ee_quat": ((4,), "unit quaternion (w, x, y, z)"),
                  "ee_target_pos": ((3,), "commanded TCP position, metres"),
                  "gripper": ((1,), "finger opening, metres")}
# observation keys a run may not read but a robot may still send (dropped, never refused);
# tactile keys by prefix (a sensor on each finger adds _left / _right)
CONTRACT_KEYS = ("rgb_wrist", "rgb_front", *STATE_CONTRACT)
TACTILE_PREFIX = "tactile_"
FRAME_SLACK_BYTES = 64 * 1024


def observation_spec(policy: DiffusionPolicy) -> dict[str, ArraySpec]:
    """Key -> shape, dtype and unit of every array the policy reads at one control step.

    These are exactly :attr:`DiffusionPolicy.observation_keys` (what
    ``PolicyRunner`` keeps in its history); an ``*_imag`` or ``vision`` run
    reads no tactile key.
    """
    spec = policy.spec
    out = {key: ArraySpec((*shape, 3), "uint8", "RGB, 0-255")
           for key, shape in zip(spec.camera_keys, spec.camera_shapes)}
    for key in spec.state_keys:
        if key not in STATE_CONTRACT:
            raise ValueError(f"the run reads proprioception key {key!r}, which the "
                             f"observation contract does not define")
        shape, unit = STATE_CONTRACT[key]
        out[key] = ArraySpec(shape, "float32", unit)
    state_dim = sum(math.prod(out[k].shape) for k in spec.state_keys)
    if state_dim != len(spec.state_min):
        raise ValueError(f"the run's proprioception has {len(spec.state_min)} values, its keys "
                         f"{list(spec.state_keys)} give {state_dim}")
    for key in policy.tactile.reads:
        if spec.tactile_modality == "tacff":
            out[key] = ArraySpec(tuple(spec.tactile_shape), "float32",
                                 "newtons [normal, shear_x, shear_y], sensor frame")
        else:
            out[key] = ArraySpec(tuple(spec.tactile_shape), "uint8", "TacRGB, 0-255")
    model = getattr(policy.tactile, "model", None)
    for key in policy.observation_keys:
        if key in out:
            continue
        if key in STATE_CONTRACT:  # the commanded position a relative policy's runner
            shape, unit = STATE_CONTRACT[key]  # reads, or the imagination's proprioception
            out[key] = ArraySpec(shape, "float32", unit)
        elif model is not None and key == model.spec.camera_key:  # the imagination's camera
            out[key] = ArraySpec((*model.spec.camera_shape, 3), "uint8", "RGB, 0-255")
    if tuple(out) != tuple(policy.observation_keys):
        raise ValueError(f"contract keys {list(out)} differ from the policy's "
                         f"{list(policy.observation_keys)}")
    return out


def default_frame_limit(spec: dict[str, ArraySpec]) -> int:
    """Bytes: twice an ``act`` request's arrays, plus 64 KiB for everything else."""
    arrays = sum(math.prod(s.shape) * np.dtype(s.dtype).itemsize for s in spec.values())
    return 2 * arrays + FRAME_SLACK_BYTES


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name other than localhost, or "" (every interface)
        return False


@dataclass(frozen=True)
class ServeConfig:
    """Where and for whom the server listens.

    host, port: the address to bind (port 0: any free port; ``PolicyServer.url``
        says which).
    token: required of every client when set (``Authorization: Bearer``);
        mandatory for a non-loopback host.
    max_frame_bytes: the largest frame accepted (None: :func:`default_frame_limit`).
    max_sessions: connections served at once; one more is told the server is full.
    uncertainty_samples: K > 0 (``*_imag`` runs only): every ``act`` reply also
        carries ``imagination``, the summary of K imagined samples of the newest
        frame at the session's last query (``PolicyRunner.imagination_uncertainty``).
    """

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    token: str | None = None
    max_frame_bytes: int | None = None
    max_sessions: int = 16
    uncertainty_samples: int = 0

    def validate(self) -> None:
        if type(self.port) is not int or not 0 <= self.port <= 65535:
            raise ValueError(f"--port must be in 0..65535, got {self.port!r}")
        if self.token is not None and not self.token:
            raise ValueError("the token is empty")
        if self.token is None and not is_loopback(self.host):
            raise ValueError(f"--host {self.host or '(every interface)'} is not a loopback "
                             f"address: serving it needs a token (--token or {TOKEN_ENV})")
        if self.max_frame_bytes is not None and self.max_frame_bytes < 1024:
            raise ValueError(f"max_frame_bytes must be >= 1024, got {self.max_frame_bytes}")
        if self.max_sessions < 1:
            raise ValueError(f"max_sessions must be >= 1, got {self.max_sessions}")
        if type(self.uncertainty_samples) is not int or self.uncertainty_samples < 0:
            raise ValueError(f"--with-uncertainty takes a number of samples >= 1, got "
                             f"{self.uncertainty_samples!r}")


class PolicyServer:
    """One policy, shared by every client session; see the module docstring.

    ``start()`` serves in a background thread (tests, benchmarks);
    ``serve_forever()`` on the calling thread (the CLI); ``stop()`` closes every
    connection. :meth:`handle` is the whole request logic, without sockets.
    """

    def __init__(self, policy: DiffusionPolicy, config: ServeConfig | None = None,
                 run: str | None = None):
        self.config = config or ServeConfig()
        self.config.validate()
        self.policy = policy.eval()
        self.run = run
        check_uncertainty_samples(policy, self.config.uncertainty_samples)  # at start
        self.spec = observation_spec(policy)
        self.max_frame_bytes = self.config.max_frame_bytes or default_frame_limit(self.spec)
        self._model_lock = threading.Lock()
        self._sessions_lock = threading.Lock()
        self._sessions = 0
        self._server = None
        self._thread: threading.Thread | None = None

    @classmethod
    def from_run(cls, run_dir: str | Path, config: ServeConfig | None = None,
                 weights: str | Path | None = None) -> PolicyServer:
        from tacimag.policy.pretrained import load_policy

        return cls(load_policy(run_dir, weights), config, run=str(run_dir))

    # ---------------------------------------------------------------- requests
    def info(self) -> dict:
        policy = self.policy
        return {"observation": {k: s.to_dict() for k, s in self.spec.items()},
                "action_dim": policy.spec.action_dim, "n_obs_steps": policy.config.n_obs_steps,
                "horizon": policy.config.horizon,
                "n_action_steps": policy.config.n_action_steps,
                "tactile": policy.config.tactile, "task": policy.spec.task,
                "run": self.run, "max_frame_bytes": self.max_frame_bytes,
                "uncertainty_samples": self.config.uncertainty_samples}

    def new_session(self, seed: int = 0) -> PolicyRunner:
        return PolicyRunner(self.policy, seed=seed, model_lock=self._model_lock,
                            uncertainty_samples=self.config.uncertainty_samples)

    def handle(self, session: PolicyRunner, frame: bytes | str) -> bytes:
        """One request frame -> its reply frame. Never raises: failures become ``error``."""
        kind = None
        try:
            if isinstance(frame, str):
                raise ProtocolError("expected a binary msgpack frame, got a text frame")
            request = unpack(frame)
            kind = check_request(request)
            if kind == "info":
                reply = self.info()
            elif kind == "reset":
                session.reset(seed=check_seed(request.get("seed")))
                reply = {"seed": session.seed}
            else:
                obs = check_observation(request.get("obs"), self.spec, CONTRACT_KEYS,
                                        (TACTILE_PREFIX,))
                queried = not session.queue
                action = session.act(obs)
                rest = session.queued_actions()
                reply = {"action": action.astype(np.float32), "queried": queried,
                         "chunk": np.concatenate([action[None].astype(np.float32), rest])}
                if session.last_uncertainty is not None:
                    reply["imagination"] = session.last_uncertainty
        except ProtocolError as exc:
            reply = {"error": str(exc)}
        except Exception as exc:  # noqa: BLE001 - the model failed: the client is told, we serve on
            log.exception("request failed")
            reply = {"error": f"internal error: {type(exc).__name__}: {exc}"}
        return pack({"version": PROTOCOL_VERSION, "kind": kind, **reply})

    # ---------------------------------------------------------------- sockets
    def _authorise(self, connection, request):
        if self.config.token is None:
            return None
        header = request.headers.get("Authorization", "")
        given = header[len("Bearer "):] if header.startswith("Bearer ") else ""
        if hmac.compare_digest(given.encode(), self.config.token.encode()):
            return None
        return connection.respond(HTTPStatus.UNAUTHORIZED,
                                  "this server needs a valid token (Authorization: Bearer)\n")

    def _connection(self, connection) -> None:
        from websockets.exceptions import ConnectionClosed

        with self._sessions_lock:
            full = self._sessions >= self.config.max_sessions
            if not full:
                self._sessions += 1
        peer = connection.remote_address
        if full:
            connection.send(pack({"version": PROTOCOL_VERSION, "kind": None, "error":
                                  f"the server is full ({self.config.max_sessions} sessions)"}))
            connection.close(1013, "server full")
            return
        log.info("session from %s opened", peer)
        try:
            session = self.new_session()
            for frame in connection:
                connection.send(self.handle(session, frame))
        except ConnectionClosed as exc:
            log.info("session from %s: %s", peer, exc)
        finally:
            with self._sessions_lock:
                self._sessions -= 1
            log.info("session from %s closed", peer)

    def _bind(self) -> None:
        from websockets.sync.server import serve

        if self._server is not None:
            raise RuntimeError("the server is already running")
        try:
            self._server = serve(self._connection, self.config.host, self.config.port,
                                 process_request=self._authorise, max_size=self.max_frame_bytes,
                                 compression=None, logger=_websockets_log)
        except OSError as exc:
            raise RuntimeError(f"cannot listen on {self.config.host}:{self.config.port}: "
                               f"{exc.strerror or exc}") from None

    @property
    def url(self) -> str:
        if self._server is None:
            raise RuntimeError("the server is not running")
        host, port = self._server.socket.getsockname()[:2]
        host = f"[{host}]" if ":" in host else host
        return f"ws://{host}:{port}"

    def start(self) -> str:
        """Serve in a background thread; returns the URL."""
        self._bind()
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True,
                                        name="tacimag-serve")
        self._thread.start()
        return self.url

    def serve_forever(self, ready=None) -> None:
        """Serve on this thread until KeyboardInterrupt; calls ``ready(url)`` once bound."""
        self._bind()
        if ready is not None:
            ready(self.url)
        try:
            self._server.serve_forever()
        finally:
            self.stop()

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server = None
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None

    def __enter__(self) -> PolicyServer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
