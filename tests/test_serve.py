"""The policy server and its client: wire format, contract checks, fuzzing, closed loop, CLI.

The runs are untrained (seeded initial weights, saved as a training run saves
them): what is tested is that the served actions are the in-process runner's,
not that they are good.
"""

import json
import pickle
import signal
import socket
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch

from tacimag.cli import main
from tacimag.imagination.config import ImaginationConfig
from tacimag.imagination.model import ImaginationSpec, TactileImagination
from tacimag.imagination.pretrained import load_pretrained, save_pretrained
from tacimag.policy.client import PolicyServerError, RemotePolicy
from tacimag.policy.config import TACTILE_CONFIGS, PolicyConfig
from tacimag.policy.deploy import PolicyRunner
from tacimag.policy.model import DiffusionPolicy, PolicySpec
from tacimag.policy.pretrained import file_sha256, load_policy, save_policy
from tacimag.policy.protocol import PROTOCOL_VERSION, ProtocolError, pack, unpack
from tacimag.policy.server import PolicyServer, ServeConfig, observation_spec
from tacimag.policy.tactile import ImaginedTactile, RealTactile, TactileSource
from tacimag.sim import make

CAMERA = (96, 96)  # the quick simulator preset's camera
STATE_MIN = (-0.2, -0.2, 0.0, -1.0, -1.0, -1.0, -1.0)
STATE_MAX = (0.2, 0.2, 0.25, 1.0, 1.0, 1.0, 1.0)
TINY_IMAGINATION = dict(block_channels=(8, 16), tacrgb_size=(16, 20), tacrgb_unshuffle=2)
TINY_POLICY = dict(down_dims=(16, 32), tactile_image_size=(24, 32))


def tiny_imagination(folder: Path) -> Path:
    spec = ImaginationSpec(task="pih", modality="tacff", camera_key="rgb_wrist",
                           camera_shape=CAMERA, state_keys=("ee_pos", "ee_quat"),
                           state_min=STATE_MIN, state_max=STATE_MAX, tactile_shape=(10, 14, 3),
                           tactile_scale=(1.0, 1.0, 1.0))
    torch.manual_seed(0)
    model = TactileImagination(ImaginationConfig.quick("tacff", **TINY_IMAGINATION), spec)
    save_pretrained(model, folder, {})
    return folder


def tiny_policy(tactile: str, imagination: Path | None = None, **overrides) -> DiffusionPolicy:
    config = PolicyConfig.quick(tactile, **{**TINY_POLICY, **overrides})
    modality, source = TACTILE_CONFIGS[tactile]
    shape = {"tacff": (10, 14, 3), "tacrgb": (120, 160, 3), None: None}[modality]
    spec = PolicySpec(task="pih", camera_keys=("rgb_wrist",), camera_shapes=(CAMERA,),
                      state_keys=("ee_pos", "ee_quat"), state_min=STATE_MIN, state_max=STATE_MAX,
                      action_dim=6, action_min=(-1.0,) * 6, action_max=(1.0,) * 6,
                      tactile_modality=modality, tactile_shape=shape,
                      tactile_mean=(0.0,) * 3 if modality == "tacff" else None,
                      tactile_std=(1.0,) * 3 if modality == "tacff" else None)
    if source == "none":
        tactile_source = TactileSource()
    elif source == "real":
        tactile_source = RealTactile(modality)
    else:
        tactile_source = ImaginedTactile(load_pretrained(imagination))
    torch.manual_seed(0)
    return DiffusionPolicy(config, spec, tactile_source)


def write_run(root: Path, tactile: str, imagination: Path | None = None, **overrides) -> Path:
    """An untrained policy run folder, as ``train-policy`` lays it out."""
    run = root / tactile
    meta = None
    if imagination is not None:
        meta = {"path": str(imagination.resolve()),
                "sha256": file_sha256(imagination / "model.safetensors")}
    save_policy(tiny_policy(tactile, imagination, **overrides), run, 0,
                {"run_dir": str(run), "tactile": tactile, "imagination": meta,
                 "data": {"path": "none", "task": "pih"}})
    return run


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("serve")
    imagination = tiny_imagination(root / "imag-tacff")
    # the fuzz test's policy queries the model ~70 times: 2 DDIM steps keep that cheap
    return {"vision": write_run(root, "vision", num_inference_steps=2),
            "ff_imag": write_run(root, "ff_imag", imagination)}


@pytest.fixture(scope="module")
def vision_server(runs):
    server = PolicyServer.from_run(runs["vision"], ServeConfig(port=0))
    server.start()
    yield server
    server.stop()


def open_socket(url: str):
    """A bare websocket connection (no RemotePolicy) that lives until closed."""
    from websockets.sync.client import connect

    return connect(url, compression=None).__enter__()


def random_obs(rng: np.random.Generator) -> dict:
    return {"rgb_wrist": rng.integers(0, 256, (*CAMERA, 3), dtype=np.uint8),
            "ee_pos": rng.uniform(-0.1, 0.1, 3).astype(np.float32),
            "ee_quat": np.array([1, 0, 0, 0], np.float32) + rng.normal(0, 0.01, 4).astype(
                np.float32),
            "ee_target_pos": rng.uniform(-0.1, 0.1, 3).astype(np.float32)}


# ------------------------------------------------------------------ wire format
def test_arrays_round_trip_and_only_plain_numeric_dtypes_travel():
    arrays = {"u8": np.arange(12, dtype=np.uint8).reshape(3, 4),
              "f4": np.linspace(-1, 1, 6, dtype=np.float32).reshape(2, 3)[:, ::2],  # strided
              "f8_big": np.arange(3, dtype=">f8"), "b": np.array([True, False]),
              "empty": np.zeros((0, 3), np.int16)}
    back = unpack(pack({"a": arrays, "s": np.float32(1.5)}))
    for key, value in arrays.items():
        np.testing.assert_array_equal(back["a"][key], value)
        assert back["a"][key].dtype == value.dtype.newbyteorder("=")
    assert back["s"] == 1.5
    with pytest.raises(TypeError, match="dtype object"):
        pack({"x": np.array([{}, 1], dtype=object)})
    forged = msgpack.packb({"x": msgpack.ExtType(1, msgpack.packb(["|O8", [1], b"\0" * 8]))})
    with pytest.raises(ProtocolError, match="dtype '|O8' refused"):
        unpack(forged)
    # a pickle is just bytes that are not msgpack: refused, never loaded
    with pytest.raises(ProtocolError):
        unpack(pickle.dumps({"version": 1, "kind": "info"}))


def test_the_contract_lists_what_each_configuration_reads(runs):
    imagined = load_policy(runs["ff_imag"])
    spec = observation_spec(imagined)
    # no tactile key for *_imag; the commanded position, which a relative policy's
    # predicted positions are turned into moves from
    assert sorted(spec) == ["ee_pos", "ee_quat", "ee_target_pos", "rgb_wrist"]
    assert "ee_target_pos" not in observation_spec(tiny_policy("vision",
                                                               position_actions="delta"))
    assert spec["rgb_wrist"].shape == (96, 96, 3) and spec["rgb_wrist"].dtype == "uint8"
    assert spec["ee_quat"].shape == (4,) and spec["ee_quat"].dtype == "float32"
    real = observation_spec(tiny_policy("ff_real"))
    assert real["tactile_ff"].shape == (10, 14, 3) and real["tactile_ff"].dtype == "float32"
    assert "newtons" in real["tactile_ff"].unit
    assert observation_spec(tiny_policy("rgb_real"))["tactile_rgb"].dtype == "uint8"


# ------------------------------------------------------------------ closed loop
def test_remote_policy_drives_the_simulator_with_the_in_process_actions(runs):
    """ff_imag: cameras and proprioception only; two sessions interleaved stay apart."""
    env = make("pih")
    with PolicyServer.from_run(runs["ff_imag"], ServeConfig(port=0)) as server:
        url = server.start()
        remote = RemotePolicy(url, seed=3)
        other = RemotePolicy(url, seed=4)  # a second client in the same steps
        local = PolicyRunner.load(runs["ff_imag"], seed=3)
        local_other = PolicyRunner.load(runs["ff_imag"], seed=4)
        obs, _ = env.reset(seed=11)
        assert "tactile_ff" in obs  # the simulator has the sensor; the run must not need it
        remote_actions, local_actions = [], []
        for _ in range(10):  # queries at steps 0 and 8
            action = remote.act(obs)
            np.testing.assert_array_equal(other.act(obs), local_other.act(obs))
            remote_actions.append(action)
            local_actions.append(local.act(obs))
            obs, *_ = env.step(action)
        # exactly equal, not to a tolerance: same weights, same generator, same float32 inputs
        np.testing.assert_array_equal(np.stack(remote_actions), np.stack(local_actions))
        assert remote.last_chunk.shape == (8 - 10 % 8 + 1, 6)
        # reset(seed) restarts the episode as PolicyRunner.reset does
        obs, _ = env.reset(seed=11)
        remote.reset(seed=3)
        np.testing.assert_array_equal(remote.act(obs), remote_actions[0])
        # a tactile key the run does not read is dropped by the server too
        reply = unpack(server.handle(server.new_session(seed=3), pack(
            {"version": PROTOCOL_VERSION, "kind": "act",
             "obs": {**{k: obs[k] for k in remote.keys}, "tactile_ff": np.zeros(3)}})))
        np.testing.assert_array_equal(reply["action"], remote_actions[0])
        remote.close()
        other.close()



def test_with_uncertainty_the_reply_carries_the_imagination_summary_and_the_same_actions(runs):
    """--with-uncertainty K: each act reply holds K imagined samples' summary of the
    newest frame at the last query, as an in-process runner computes it; the actions
    are those of a server without it (the samples have a generator of their own)."""
    env = make("pih")
    local = PolicyRunner.load(runs["ff_imag"], seed=5, uncertainty_samples=4)
    plain = PolicyRunner.load(runs["ff_imag"], seed=5)
    with PolicyServer.from_run(runs["ff_imag"], ServeConfig(port=0, uncertainty_samples=4)
                               ) as server:
        remote = RemotePolicy(server.start(), seed=5)
        assert remote.info["uncertainty_samples"] == 4
        obs, _ = env.reset(seed=12)
        summaries = []
        for _ in range(9):  # queries at steps 0 and 8
            action = remote.act(obs)
            np.testing.assert_array_equal(action, local.act(obs))
            np.testing.assert_array_equal(action, plain.act(obs))
            got, want = remote.last_uncertainty, local.last_uncertainty
            assert got["samples"] == 4
            assert got["contact_probability"] == want["contact_probability"]
            assert got["spread"] == want["spread"]
            np.testing.assert_array_equal(got["mean"], want["mean"])
            summaries.append(got)
            obs, *_ = env.step(action)
        remote.close()
    first = summaries[0]
    assert 0.0 <= first["contact_probability"] <= 1.0 and first["spread"] >= 0.0
    assert first["mean"].shape == (10, 14, 3) and first["mean"].dtype == np.float32
    # between queries the reply repeats the last query's summary; a query renews it
    assert summaries[7]["spread"] == first["spread"]
    assert summaries[8]["spread"] != first["spread"]
    assert plain.last_uncertainty is None
    with pytest.raises(ValueError, match="needs an \\*_imag run"):
        PolicyRunner.load(runs["vision"], uncertainty_samples=4)


# ------------------------------------------------------------------ malformed input
def malformed(rng: np.random.Generator, good: dict, limit: int) -> tuple[str, object]:
    """One seeded malformed request: (what it is, the frame: bytes, or str for a text frame)."""

    def act(obs, **extra):
        return pack({"version": PROTOCOL_VERSION, "kind": "act", "obs": obs, **extra})

    def ext(dtype, shape, data):
        return msgpack.ExtType(1, msgpack.packb([dtype, shape, data]))

    key = ["rgb_wrist", "ee_pos", "ee_quat"][rng.integers(3)]
    kind = rng.integers(20)
    if kind == 0:
        return "garbage", rng.bytes(int(rng.integers(1, 300)))
    if kind == 1:
        frame = act(good)
        return "truncated", frame[: int(rng.integers(0, len(frame)))]
    if kind == 2:
        return "not a map", msgpack.packb([1, "a", None, 2.5][rng.integers(4)])
    if kind == 3:
        version = [0, 2, "1", None, True, 1.0][rng.integers(6)]
        return "version", pack({"version": version, "kind": "info"})
    if kind == 4:
        return "kind", pack({"version": PROTOCOL_VERSION,
                             "kind": ["step", 3, None, "ACT"][rng.integers(4)]})
    if kind == 5:
        return "extra field", act(good, priority=1)
    if kind == 6:
        return "obs", pack({"version": PROTOCOL_VERSION, "kind": "act",
                            **([{}, {"obs": [1, 2]}, {"obs": 7}][rng.integers(3)])})
    if kind == 7:
        return "missing key", act({k: v for k, v in good.items() if k != key})
    if kind == 8:
        return "unknown key", act({**good, ["rgb_wirst", "pos", "x" * 40][rng.integers(3)]:
                                   good["ee_pos"]})
    if kind == 9:
        # up to 2 bytes per camera value: a wider one would be an oversized frame (below)
        dtypes = [np.int8, np.uint16, np.bool_, np.float16] + [np.float64, np.int32] * (
            key != "rgb_wrist")
        dtype = dtypes[rng.integers(len(dtypes))]
        return "dtype", act({**good, key: good[key].astype(dtype)})
    if kind == 10:
        value = good[key]
        shapes = [value[None], np.concatenate([value.reshape(-1), value.reshape(-1)[:1]]),
                  value[..., :-1], np.zeros(0, value.dtype)]
        return "shape", act({**good, key: shapes[rng.integers(4)]})
    if kind == 11:
        bad = good["ee_pos"].copy() if key == "rgb_wrist" else good[key].copy()
        bad[rng.integers(len(bad))] = [np.nan, np.inf, -np.inf][rng.integers(3)]
        return "nan", act({**good, "ee_pos" if key == "rgb_wrist" else key: bad})
    if kind == 12:
        return "not an array", act({**good, key: [[1.0, 2.0, 3.0], 5, "abc", b"xyz"][
            rng.integers(4)]})
    if kind == 13:
        forged = [ext("|O8", [3], b"\0" * 24), ext("<U4", [3], b"\0" * 48),
                  ext("|V8", [3], b"\0" * 24), ext("<c8", [3], b"\0" * 24),
                  ext("i4,f8", [3], b"\0" * 36), ext("<f4", [-3], b""),
                  ext("<f4", [3.0], b"\0" * 12), ext("<f4", [3], b"\0" * 11),
                  ext("<f4", [2**40], b"\0" * 12), ext("<f4", [1] * 9, b"\0" * 4),
                  msgpack.ExtType(2, b"\0" * 12), msgpack.ExtType(1, b"\xc1\xc1"),
                  ext(b"<f4", [3], b"\0" * 12), ext("<f4", [3], "text")]
        value = forged[rng.integers(len(forged))]
        return "forged array", msgpack.packb({"version": PROTOCOL_VERSION, "kind": "act",
                                              "obs": {**{k: None for k in good}, key: value}})
    if kind == 14:
        seed = [-1, 2**64 - 1, "0", 1.5, True, [0]][rng.integers(6)]
        return "seed", pack({"version": PROTOCOL_VERSION, "kind": "reset", "seed": seed})
    if kind == 15:
        return "text frame", json.dumps({"version": 1, "kind": "info"})
    if kind == 16:
        return "pickle", pickle.dumps({"version": 1, "kind": "act", "obs": good})
    if kind == 17:
        return "nesting", b"\x91" * int(rng.integers(1500, 20000)) + b"\x00"
    if kind == 18:
        return "map keys", msgpack.packb({1: 2, "version": 1})
    return "trailing bytes", act(good) + rng.bytes(int(rng.integers(1, 9)))


def test_fuzz_500_malformed_messages_each_refused_and_the_server_serves_on(runs, vision_server):
    from websockets.exceptions import ConnectionClosed

    url = vision_server.url
    rng = np.random.default_rng(2024)
    good = RemotePolicy(url, seed=7)
    reference = PolicyRunner.load(runs["vision"], seed=7)
    attacker = open_socket(url)
    seen = {}
    for i in range(520):
        what, frame = malformed(rng, random_obs(rng), vision_server.max_frame_bytes)
        # one in four arrives on the good client's own session: refused without effect on it
        target = good._connection if i % 4 == 0 else attacker
        target.send(frame)
        reply = unpack(target.recv(timeout=10))
        assert reply.get("error"), (what, reply)
        assert "\n" not in reply["error"]
        seen[what] = seen.get(what, 0) + 1
        obs = random_obs(rng)
        action = good.act(obs)  # a good request, answered after every malformed one
        np.testing.assert_array_equal(action, reference.act(obs))
    # oversized frames: the connection that sent one is closed (1009), the others go on
    for size in (vision_server.max_frame_bytes + 1, 3 * vision_server.max_frame_bytes):
        attacker.send(b"\x80" * size)
        with pytest.raises(ConnectionClosed) as closed:
            attacker.recv(timeout=10)
        assert closed.value.rcvd.code == 1009
        attacker = open_socket(url)
        obs = random_obs(rng)
        np.testing.assert_array_equal(good.act(obs), reference.act(obs))
    # bytes that are not even a websocket: dropped, the server goes on
    host, port = url.removeprefix("ws://").split(":")
    with socket.create_connection((host, int(port))) as raw:
        raw.sendall(b"\x16\x03\x01 not http\r\n\r\n" + rng.bytes(200))
        raw.settimeout(10)
        answer = raw.recv(4096)  # the socket closed, or an HTTP 4xx
        assert answer == b"" or answer.startswith(b"HTTP/1.1 4"), answer
    obs = random_obs(rng)
    np.testing.assert_array_equal(good.act(obs), reference.act(obs))
    assert len(seen) == 20 and sum(seen.values()) == 520, seen
    with pytest.raises(PolicyServerError, match="shape"):
        good.act({**obs, "ee_pos": np.zeros(4, np.float32)})
    attacker.close()
    good.close()


def test_the_client_names_the_problems_it_meets(vision_server):
    client = RemotePolicy(vision_server.url)
    obs = random_obs(np.random.default_rng(0))
    with pytest.raises(PolicyServerError, match=r"lacks \['ee_quat'\]"):
        client.act({k: v for k, v in obs.items() if k != "ee_quat"})
    with pytest.raises(PolicyServerError, match="dtype int16"):
        client.act({**obs, "rgb_wrist": obs["rgb_wrist"].astype(np.int16)})
    with pytest.raises(PolicyServerError, match="exceeds the server's limit"):
        client.act({**obs, "rgb_wrist": np.zeros((1000, 1000, 3), np.uint8)})
    # float64 proprioception is sent as float32, as PolicyRunner would read it
    as_float64 = {**obs, "ee_pos": obs["ee_pos"].astype(np.float64)}
    np.testing.assert_array_equal(client.act(as_float64),
                                  PolicyRunner.load(vision_server.run).act(obs))
    client.close()


# ------------------------------------------------------------------ access
def test_a_token_is_checked_and_a_public_address_needs_one(runs, monkeypatch):
    monkeypatch.delenv("TACIMAG_TOKEN", raising=False)
    with pytest.raises(ValueError, match="not a loopback address"):
        ServeConfig(host="0.0.0.0").validate()
    ServeConfig(host="0.0.0.0", token="s3cret").validate()
    ServeConfig(host="::1").validate()
    with PolicyServer.from_run(runs["vision"], ServeConfig(port=0, token="s3cret",
                                                            max_sessions=1)) as server:
        url = server.start()
        for token in (None, "wrong", "s3cret-and-more"):
            with pytest.raises(PolicyServerError, match="HTTP 401"):
                RemotePolicy(url, token=token)
        monkeypatch.setenv("TACIMAG_TOKEN", "s3cret")
        client = RemotePolicy(url)
        assert client.info["tactile"] == "vision"
        with pytest.raises(PolicyServerError, match="full"):
            RemotePolicy(url)
        client.close()


def test_cli_refusals_are_one_line(runs, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("TACIMAG_TOKEN", raising=False)
    for argv, expected in (
        (["serve", "--run", str(runs["vision"]), "--host", "0.0.0.0"], "not a loopback"),
        (["serve", "--run", str(tmp_path / "nothing")], "no such policy run folder"),
        (["serve", "--run", str(runs["vision"]), "--port", "70000"], "--port"),
        (["serve", "--run", str(runs["vision"]), "--with-uncertainty"], "needs an *_imag run"),
        (["serve", "--run", str(runs["ff_imag"]), "--with-uncertainty", "-1"],
         "--with-uncertainty"),
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("tacimag: error:") and expected in err and "\n" not in err


def test_cli_serve_prints_its_address_and_stops_on_ctrl_c(runs, capsys):
    """In process (a subprocess would spend seconds importing torch): a client thread
    acts once, then sends the main thread a real SIGINT, as Ctrl-C does."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    acted = []

    def client():
        try:
            deadline = time.monotonic() + 30
            while True:  # until the command has loaded the run and bound the port
                try:
                    policy = RemotePolicy(f"ws://127.0.0.1:{port}", timeout=10)
                    break
                except PolicyServerError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.05)
            acted.append(policy.act(random_obs(np.random.default_rng(0))).shape)
            policy.close()
        finally:
            signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)

    # A process started in the background by a non-interactive shell (`cmd &`, as CI
    # may be) inherits SIGINT ignored, and Python then keeps it ignored: give the
    # test the handler an interactive Ctrl-C meets.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        thread = threading.Thread(target=client)
        thread.start()
        assert main(["serve", "--run", str(runs["vision"]), "--port", str(port)]) == 0
        thread.join()
    finally:
        signal.signal(signal.SIGINT, previous)
    out = capsys.readouterr().out
    assert f"at ws://127.0.0.1:{port} (no token; Ctrl-C stops)" in out and "stopped" in out
    assert acted == [(6,)]


def test_bench_serve_measures_remote_against_in_process(runs):
    from tacimag.policy.bench import bench_serve_one, format_bench_serve

    row = bench_serve_one(load_policy(runs["vision"]), {"run": "tiny"}, repeats=2, clients=2,
                          queries_per_client=1)
    assert row["remote_query_ms"] > 0 and row["in_process_query_ms"] > 0
    assert row["queries_per_s_1_client"] > 0 and row["queries_per_s_2_clients"] > 0
    assert row["request_bytes"] > 96 * 96 * 3  # the camera frame travels whole
    assert "tiny" in format_bench_serve([row])
