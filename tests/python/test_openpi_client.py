"""Compatibility of an atvla server with the real openpi client (PyPI openpi-client 0.1.2).

The fast tests share one server (ATVLA_SERVER_CMD); slow-policy tests start their own
(ATVLA_SLOW_SERVER_CMD). Requests the openpi client cannot produce (garbage bytes, text frames, oversized
frames, a disconnect mid-inference) are sent with raw `websockets`, configured like the client
(no compression, no size cap, default 20 s keepalive).

With ATVLA_EXPECT_REFINED=1 (tests/python/run.sh: `atvla serve --tau 0` on a random tiny AtVLA
checkpoint with register tokens and a crop-position MLP) every reply is also checked for the
refinement it reports: `fired` and `refined` true and `box` four fractions with x1 < x2, y1 < y2.
"""

from __future__ import annotations

import json
import os
import pathlib
import struct
import threading
import time
import urllib.request

import numpy as np
import pytest
import websockets.exceptions
import websockets.sync.client
from openpi_client import image_tools
from openpi_client import msgpack_numpy
from openpi_client import websocket_client_policy

from conftest import HOST, expect_refined, server_kinds

# The server's message limit (ServerConfig::max_message_bytes default: 16 MiB).
MAX_MESSAGE_BYTES = int(os.environ.get("ATVLA_MAX_MESSAGE_BYTES", 16 << 20))


def libero_obs(seed: int = 0) -> dict:
    """A request exactly like openpi's examples/libero/main.py builds it."""
    rng = np.random.default_rng(seed)
    raw = rng.integers(0, 256, size=(256, 256, 3), dtype=np.uint8)
    img = np.ascontiguousarray(raw[::-1, ::-1])
    img = image_tools.convert_to_uint8(image_tools.resize_with_pad(img, 224, 224))
    return {
        "observation/image": img,
        "observation/wrist_image": img.copy(),
        "observation/state": rng.normal(size=8).astype(np.float64),
        "prompt": "pick up the black bowl between the plate and the ramekin and place it on the plate",
    }


def native_obs(seed: int = 0, height: int = 256, width: int = 256) -> dict:
    """openpi's LIBERO request at the render's own resolution: rotated 180°, never resized."""
    rng = np.random.default_rng(seed)
    raw = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    img = np.ascontiguousarray(raw[::-1, ::-1])
    return {
        "observation/image": img,
        "observation/wrist_image": np.ascontiguousarray(img[::-1]),
        "observation/state": rng.normal(size=8).astype(np.float64),
        "prompt": "pick up the black bowl between the plate and the ramekin and place it on the plate",
    }


def client(port: int, **kw) -> websocket_client_policy.WebsocketClientPolicy:
    return websocket_client_policy.WebsocketClientPolicy(HOST, port, **kw)


def check_refined(result: dict) -> None:
    """What `atvla serve --tau 0` must report on every reply: the gate fired and the refined chunk
    came back, cut at a box inside the image."""
    assert result.get("fired") is True, f"fired = {result.get('fired')!r}"
    assert result.get("refined") is True, f"refined = {result.get('refined')!r} ({result.get('atvla')})"
    box = result.get("box")
    assert isinstance(box, list) and len(box) == 4, f"box = {box!r}"
    assert all(isinstance(v, float) and 0.0 <= v <= 1.0 for v in box), box
    x1, y1, x2, y2 = box
    assert x1 < x2 and y1 < y2, box
    assert isinstance(result.get("box_camera"), int), result.get("box_camera")


def check_libero_reply(result: dict, refined: bool | None = None) -> np.ndarray:
    actions = result["actions"]
    assert isinstance(actions, np.ndarray), f"actions must decode to an ndarray, got {type(actions)}"
    assert actions.ndim == 2 and actions.shape[1] == 7, actions.shape
    assert actions.shape[0] >= 5, "the LIBERO client executes 5 rows per chunk"
    assert actions.dtype in (np.float32, np.float64), actions.dtype
    assert np.isfinite(actions).all()
    # What examples/libero/main.py does with each row.
    assert len(actions[0].tolist()) == 7
    assert isinstance(result["server_timing"]["infer_ms"], float)
    if expect_refined() if refined is None else refined:
        check_refined(result)
    return actions


def assert_serves(port: int, refined: bool | None = None) -> None:
    c = client(port)
    check_libero_reply(c.infer(libero_obs()), refined)


def raw_connect(port: int):
    ws = websockets.sync.client.connect(f"ws://{HOST}:{port}", compression=None, max_size=None, open_timeout=10)
    metadata = msgpack_numpy.unpackb(ws.recv(timeout=10))
    assert isinstance(metadata, dict)
    return ws


def expect_error_then_close(ws, contains: str | None = None) -> str:
    msg = ws.recv(timeout=30)
    assert isinstance(msg, str), f"errors must be text frames, got {type(msg)}"
    if contains:
        assert contains in msg, msg
    with pytest.raises(websockets.exceptions.ConnectionClosed) as info:
        ws.recv(timeout=10)
    assert info.value.rcvd is not None and info.value.rcvd.code == 1011, info.value
    return msg


def test_healthz(server):
    with urllib.request.urlopen(f"http://{HOST}:{server.port}/healthz", timeout=5) as r:
        assert r.status == 200
        assert r.read() == b"OK\n"


def test_metadata_received(server):
    c = client(server.port)
    meta = c.get_server_metadata()
    assert isinstance(meta, dict)
    if expect_refined():
        assert meta.get("policy") == "atvla" and meta.get("mode") == "atvla", meta
        assert meta.get("tau") == 0.0, meta
        # The refine path needs the registers of the served checkpoint (eq. aug-prefix).
        assert meta.get("num_registers", 0) > 0, meta


def test_served_checkpoint_has_registers_and_crop_position_mlp():
    """The checkpoint run.sh serves (ATVLA_TEST_CHECKPOINT) carries what the whole refine path
    uses: register tokens and the crop-position MLP, under the checkpoint's key names."""
    ckpt = os.environ.get("ATVLA_TEST_CHECKPOINT")
    if not ckpt:
        pytest.skip("ATVLA_TEST_CHECKPOINT not set (tests/python/run.sh sets it)")
    cfg = json.loads((pathlib.Path(ckpt) / "atvla.json").read_text())
    assert cfg["vision"]["num_registers"] > 0, cfg["vision"]
    assert cfg.get("crop_pos_hidden", 0) > 0, cfg
    raw = (pathlib.Path(ckpt) / "model.safetensors").read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    names = json.loads(raw[8 : 8 + n])
    assert any(k.endswith("crop_pos_mlp.fc1.weight") for k in names), sorted(names)[:10]
    assert any(k.endswith("embeddings.register_tokens") for k in names), sorted(names)[:10]


def test_libero_actions_shape_and_dtype(server):
    c = client(server.port)
    shapes = set()
    for i in range(3):
        result = c.infer(libero_obs(i))
        shapes.add(check_libero_reply(result).shape)
        if i > 0:
            assert isinstance(result["server_timing"]["prev_total_ms"], float)
    assert len(shapes) == 1, "constant action chunk shape"


def test_libero_inputs_variants_are_accepted(server):
    """openpi's LiberoInputs also accepts CHW and float images in [0, 1]."""
    obs = libero_obs()
    obs["observation/image"] = np.transpose(obs["observation/image"], (2, 0, 1)).copy()
    obs["observation/wrist_image"] = obs["observation/wrist_image"].astype(np.float32) / 255.0
    obs["observation/state"] = obs["observation/state"].astype(np.float32)
    check_libero_reply(client(server.port).infer(obs))


def _chw(obs: dict) -> dict:
    for k in ("observation/image", "observation/wrist_image"):
        obs[k] = np.ascontiguousarray(np.transpose(obs[k], (2, 0, 1)))
    return obs


def _float01(obs: dict) -> dict:
    for k in ("observation/image", "observation/wrist_image"):
        obs[k] = obs[k].astype(np.float32) / 255.0
    return obs


# Camera sizes a client may send as rendered: LIBERO's native 256², a 320-wide × 256-high camera,
# 640×480 (VGA); HWC or CHW; uint8 or float32 in [0, 1]. The server resizes to the model itself.
NATIVE_REQUESTS = {
    "libero256_hwc_u8": lambda: native_obs(1, 256, 256),
    "320x256_hwc_u8": lambda: native_obs(2, 256, 320),
    "640x480_hwc_u8": lambda: native_obs(3, 480, 640),
    "libero256_chw_u8": lambda: _chw(native_obs(4, 256, 256)),
    "640x480_chw_u8": lambda: _chw(native_obs(5, 480, 640)),
    "libero256_hwc_float01": lambda: _float01(native_obs(6, 256, 256)),
    "320x256_chw_float01": lambda: _chw(_float01(native_obs(7, 256, 320))),
}


@pytest.mark.parametrize("name", sorted(NATIVE_REQUESTS))
def test_native_resolution_requests_are_accepted(server, name):
    obs = NATIVE_REQUESTS[name]()
    check_libero_reply(client(server.port).infer(obs))


def _float_0_255(obs):
    obs["observation/image"] = obs["observation/image"].astype(np.float32)
    obs["observation/image"].flat[5] = 200.0


def _nan_pixel(obs):
    _float01(obs)
    obs["observation/image"][10, 20, 1] = np.nan


def _zero_size(obs):
    obs["observation/image"] = np.zeros((0, 256, 3), dtype=np.uint8)


# (mutation of a native 256² request, fragments the error text must contain)
REFUSED_IMAGES = {
    "float_0_255": (_float_0_255, ["observation/image", "outside [0, 1]"]),
    "nan_pixel": (_nan_pixel, ["observation/image", "NaN", "not finite"]),
    "zero_size": (_zero_size, ["observation/image", "empty image", "[0, 256, 3]"]),
}


@pytest.mark.parametrize("name", sorted(REFUSED_IMAGES))
def test_bad_images_are_refused_by_name(server, name):
    mutate, fragments = REFUSED_IMAGES[name]
    obs = native_obs(8)
    mutate(obs)
    with pytest.raises(RuntimeError, match="Error in inference server") as info:
        client(server.port).infer(obs)
    msg = str(info.value)
    for f in fragments:
        assert f in msg, f"{f!r} not in {msg!r}"
    assert server.alive()
    assert_serves(server.port)


def test_huge_image_is_refused_by_name(server):
    """A 20000×20000 image (1.2 GB) cannot travel under the message limit, so this frame only
    declares that shape over a few bytes: the server must name the size, not the byte count."""
    import msgpack

    obs = native_obs(9)
    payload = dict(obs)
    payload["observation/image"] = {
        b"__ndarray__": True,
        b"data": b"\0" * 64,
        b"dtype": "|u1",
        b"shape": [20000, 20000, 3],
    }
    ws = raw_connect(server.port)
    ws.send(msgpack.packb(payload, default=msgpack_numpy.pack_array, use_bin_type=True))
    msg = expect_error_then_close(ws)
    assert "observation/image" in msg and "20000x20000" in msg and "pixels" in msg, msg
    assert server.alive()
    assert_serves(server.port)


def test_several_clients_at_once(server):
    errors: list[BaseException] = []

    def run(seed: int) -> None:
        try:
            c = client(server.port)
            for i in range(5):
                check_libero_reply(c.infer(libero_obs(seed * 10 + i)))
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=run, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors
    assert server.alive()


def test_request_while_another_computes(slow_server_factory):
    srv = slow_server_factory(2000)
    results: dict[str, object] = {}

    def first() -> None:
        try:
            results["a"] = client(srv.port).infer(libero_obs(1))
        except BaseException as e:  # noqa: BLE001
            results["a"] = e

    t = threading.Thread(target=first)
    t.start()
    time.sleep(0.3)
    t0 = time.monotonic()
    b = client(srv.port)  # connects and gets metadata while A's inference runs
    assert time.monotonic() - t0 < 1.5, "connection accepted during inference"
    check_libero_reply(b.infer(libero_obs(2)))
    t.join(timeout=60)
    assert isinstance(results.get("a"), dict), results
    check_libero_reply(results["a"])


# Bad requests the openpi client itself can send: the server answers with a text frame (the client
# raises RuntimeError), closes that connection, and keeps serving new ones.
def _wrong_dtype(obs):
    obs["observation/image"] = obs["observation/image"].astype(np.int64)


def _wrong_shape(obs):
    obs["observation/image"] = obs["observation/image"][:, :, 0].copy()


def _wrong_state_len(obs):
    obs["observation/state"] = obs["observation/state"][:7].copy()


def _nan_state(obs):
    obs["observation/state"][3] = np.nan


def _missing_key(obs):
    del obs["observation/wrist_image"]


def _big_endian(obs):
    obs["observation/state"] = obs["observation/state"].astype(">f8")


def _list_image(obs):
    obs["observation/image"] = obs["observation/image"].tolist()


@pytest.mark.parametrize(
    "mutate",
    [_wrong_dtype, _wrong_shape, _wrong_state_len, _nan_state, _missing_key, _big_endian, _list_image],
    ids=lambda f: f.__name__.strip("_"),
)
def test_bad_request_via_openpi_client(server, mutate):
    obs = libero_obs()
    mutate(obs)
    c = client(server.port)
    with pytest.raises(RuntimeError, match="Error in inference server"):
        c.infer(obs)
    assert server.alive()
    assert_serves(server.port)


def test_garbage_bytes(server):
    ws = raw_connect(server.port)
    ws.send(b"\xde\xad\xbe\xef this is not msgpack")
    expect_error_then_close(ws)
    assert_serves(server.port)


def test_text_frame(server):
    ws = raw_connect(server.port)
    ws.send("hello")
    expect_error_then_close(ws)
    assert_serves(server.port)


def test_str_keyed_ndarray(server):
    """An array packed with str keys (a common porting bug) is refused, not misread."""
    import msgpack

    obs = libero_obs()
    state = obs.pop("observation/state")
    payload = dict(obs)
    payload["observation/state"] = {"__ndarray__": True, "data": state.tobytes(), "dtype": "<f8", "shape": [8]}
    ws = raw_connect(server.port)
    ws.send(msgpack.packb(payload, default=msgpack_numpy.pack_array, use_bin_type=True))
    expect_error_then_close(ws)
    assert_serves(server.port)


def test_oversized_frame(server):
    ws = raw_connect(server.port)
    try:
        ws.send(b"\x00" * (MAX_MESSAGE_BYTES + (1 << 20)))
        msg = ws.recv(timeout=30)
        assert isinstance(msg, str), "an oversized request gets an error text, never actions"
    except (websockets.exceptions.ConnectionClosed, OSError):
        pass  # the server may close before the client has read the error text
    finally:
        ws.close()
    assert server.alive()
    assert_serves(server.port)


def test_disconnect_mid_inference(server):
    for _ in range(3):
        ws = raw_connect(server.port)
        ws.send(msgpack_numpy.packb(libero_obs()))
        ws.close()
    assert server.alive()
    assert_serves(server.port)


def test_disconnect_mid_slow_inference(slow_server_factory):
    srv = slow_server_factory(1500)
    ws = raw_connect(srv.port)
    ws.send(msgpack_numpy.packb(libero_obs()))
    time.sleep(0.2)
    ws.close()
    assert srv.alive()
    assert_serves(srv.port)


@pytest.mark.parametrize("kind", server_kinds())
def test_api_key(server_factory, kind):
    srv = server_factory(kind, "--api-key", "s3cret")
    refined = expect_refined() and kind == "configured"
    check_libero_reply(client(srv.port, api_key="s3cret").infer(libero_obs()), refined)
    for key in (None, "wrong"):
        with pytest.raises(websockets.exceptions.InvalidStatus) as info:
            client(srv.port, api_key=key)
        assert info.value.response.status_code == 401


@pytest.mark.parametrize("kind", server_kinds())
def test_slow_inference_keeps_the_connection(slow_server_factory, kind):
    """A 50 s inference outlasts two 20 s keepalive windows; pongs must still flow (the real server
    sleeps through --debug-delay-ms inside its inference, the stub through --sleep-ms)."""
    srv = slow_server_factory(50_000, kind)
    c = client(srv.port)
    t0 = time.monotonic()
    result = c.infer(libero_obs())
    elapsed = time.monotonic() - t0
    check_libero_reply(result, expect_refined() and kind == "configured")
    assert elapsed >= 45, elapsed
    # The connection is still healthy: keepalive ping round trip.
    pong = c._ws.ping()
    assert pong.wait(timeout=5)
