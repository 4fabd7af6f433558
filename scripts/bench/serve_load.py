#!/usr/bin/env python3
"""Load benchmark: atvla-serve (stub policy) vs a minimal Python websockets server, same protocol.

Both servers answer LIBERO-shaped requests with a stub policy (zeros of [horizon, 32], sliced to 7 dims,
state added back on the 6 delta dims, optionally after a sleep). The Python server is the openpi way of
serving: asyncio `websockets` + `openpi_client.msgpack_numpy`, inference called inline in the handler.
The load generator is one asyncio process with N concurrent connections sending a pre-packed 301 KB
request, so client-side packing cost is the same for both servers.

    .venv-serve-tests/bin/python scripts/bench/serve_load.py            # builds the release stub_server
    .venv-serve-tests/bin/python scripts/bench/serve_load.py --clients 1 4 16 --seconds 5 --sleep-ms 0

Reports requests/s and client round-trip latency p50/p90/p99 per concurrency level, and the server
overhead per request at concurrency 1: round trip − server-reported policy time. Loopback only; every
loop is bounded by --seconds and --max-requests.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import pathlib
import shlex
import signal
import socket
import statistics
import subprocess
import sys
import time
import urllib.request

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]
HOST = "127.0.0.1"


# --------------------------------------------------------------------------------------------------
# Reference Python server (run in a subprocess with --serve-python PORT).


def run_python_server(port: int, horizon: int, sleep_ms: float) -> None:
    import http

    import websockets
    import websockets.asyncio.server as ws_server
    from openpi_client import msgpack_numpy

    def stub_infer(obs: dict) -> dict:
        # Touch the inputs the way LiberoInputs does, then return a LIBERO-sized chunk.
        np.asarray(obs["observation/image"])
        np.asarray(obs["observation/wrist_image"])
        state = np.asarray(obs["observation/state"], dtype=np.float64)
        if sleep_ms:
            time.sleep(sleep_ms / 1000)
        actions = np.zeros((horizon, 32), dtype=np.float32)[:, :7].astype(np.float64)
        actions[:, :6] += state[:6]
        return {"actions": actions.astype(np.float32)}

    async def handler(ws):
        packer = msgpack_numpy.Packer()
        await ws.send(packer.pack({}))
        prev_total = None
        while True:
            try:
                t0 = time.monotonic()
                obs = msgpack_numpy.unpackb(await ws.recv())
                t1 = time.monotonic()
                out = stub_infer(obs)
                infer_s = time.monotonic() - t1
                out["policy_timing"] = {"infer_ms": infer_s * 1000}
                out["server_timing"] = {"infer_ms": infer_s * 1000}
                if prev_total is not None:
                    out["server_timing"]["prev_total_ms"] = prev_total * 1000
                await ws.send(packer.pack(out))
                prev_total = time.monotonic() - t0
            except websockets.ConnectionClosed:
                return

    def health(connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    async def main():
        async with ws_server.serve(
            handler, HOST, port, compression=None, max_size=None, process_request=health
        ) as server:
            await server.serve_forever()

    asyncio.run(main())


# --------------------------------------------------------------------------------------------------
# Load generator.


def libero_request() -> bytes:
    from openpi_client import msgpack_numpy

    rng = np.random.default_rng(0)
    obs = {
        "observation/image": rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=8),
        "prompt": "pick up the black bowl between the plate and the ramekin and place it on the plate",
    }
    return msgpack_numpy.packb(obs)


async def one_client(port: int, request: bytes, deadline: float, budget: list[int], out: list[tuple[float, float]]):
    import websockets.asyncio.client as ws_client
    from openpi_client import msgpack_numpy

    async with ws_client.connect(f"ws://{HOST}:{port}", compression=None, max_size=None) as ws:
        await ws.recv()  # metadata
        while time.monotonic() < deadline and budget[0] > 0:
            budget[0] -= 1
            t0 = time.perf_counter()
            await ws.send(request)
            reply = await ws.recv()
            rtt = (time.perf_counter() - t0) * 1000
            if isinstance(reply, str):
                raise RuntimeError(f"server error: {reply}")
            r = msgpack_numpy.unpackb(reply)
            assert r["actions"].shape[1] == 7
            out.append((rtt, float(r["policy_timing"]["infer_ms"])))


async def run_level(port: int, request: bytes, clients: int, seconds: float, max_requests: int) -> dict:
    # Warm-up (connections, allocator, caches), not measured.
    await one_client(port, request, time.monotonic() + 2, [10], [])
    samples: list[tuple[float, float]] = []
    budget = [max_requests]
    t0 = time.monotonic()
    await asyncio.gather(*(one_client(port, request, t0 + seconds, budget, samples) for _ in range(clients)))
    wall = time.monotonic() - t0
    rtts = sorted(s[0] for s in samples)
    q = lambda p: rtts[min(len(rtts) - 1, int(p * len(rtts)))]  # noqa: E731
    return {
        "clients": clients,
        "requests": len(rtts),
        "rps": len(rtts) / wall,
        "p50_ms": q(0.50),
        "p90_ms": q(0.90),
        "p99_ms": q(0.99),
        "overhead_ms": statistics.median(r - p for r, p in samples),
    }


# --------------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def start(cmd: list[str], port: int, log: pathlib.Path) -> subprocess.Popen:
    f = open(log, "w")
    proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, start_new_session=True, cwd=ROOT)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"server exited: {' '.join(cmd)}\n{log.read_text()[-2000:]}")
        try:
            with urllib.request.urlopen(f"http://{HOST}:{port}/healthz", timeout=1):
                return proc
        except OSError:
            time.sleep(0.1)
    stop(proc)
    raise SystemExit(f"server not healthy: {' '.join(cmd)}")


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--seconds", type=float, default=5.0, help="measurement time per level")
    ap.add_argument("--max-requests", type=int, default=5000, help="request cap per level")
    ap.add_argument("--sleep-ms", type=float, default=0.0, help="simulated inference time")
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--max-concurrency", type=int, default=1, help="atvla-serve inference slots")
    ap.add_argument("--rust-bin", default=None, help="stub_server binary (default: build the release example)")
    ap.add_argument("--json", type=pathlib.Path, default=None, help="also write results here")
    ap.add_argument("--serve-python", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()

    if args.serve_python is not None:
        run_python_server(args.serve_python, args.horizon, args.sleep_ms)
        return

    rust_bin = args.rust_bin
    if rust_bin is None:
        subprocess.run(["cargo", "build", "-q", "--release", "-p", "atvla-serve", "--example", "stub_server"], cwd=ROOT, check=True)
        target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
        rust_bin = str(target / "release" / "examples" / "stub_server")

    request = libero_request()
    print(f"request: {len(request)} bytes, horizon {args.horizon}, stub sleep {args.sleep_ms} ms, {os.cpu_count()} CPUs")
    results = {}
    logdir = pathlib.Path(os.environ.get("TMPDIR", "/tmp"))
    servers = {
        "atvla-serve": lambda p: [
            rust_bin, "--port", str(p), "--horizon", str(args.horizon), "--sleep-ms", str(int(args.sleep_ms)),
            "--max-concurrency", str(args.max_concurrency),
        ],
        "python-websockets": lambda p: [
            sys.executable, __file__, "--serve-python", str(p), "--horizon", str(args.horizon), "--sleep-ms", str(args.sleep_ms),
        ],
    }
    for name, make_cmd in servers.items():
        port = free_port()
        cmd = make_cmd(port)
        env_log = logdir / f"serve_load_{name}.log"
        proc = start(cmd, port, env_log)
        try:
            results[name] = [
                asyncio.run(run_level(port, request, n, args.seconds, args.max_requests)) for n in args.clients
            ]
        finally:
            stop(proc)
        print(f"  {name}: done ({shlex.join(cmd[:1])})")

    print()
    print(f"{'server':<18} {'clients':>7} {'requests':>8} {'req/s':>8} {'p50 ms':>8} {'p90 ms':>8} {'p99 ms':>8} {'overhead ms':>11}")
    for name, rows in results.items():
        for r in rows:
            print(
                f"{name:<18} {r['clients']:>7} {r['requests']:>8} {r['rps']:>8.1f} {r['p50_ms']:>8.2f} "
                f"{r['p90_ms']:>8.2f} {r['p99_ms']:>8.2f} {r['overhead_ms']:>11.2f}"
            )
    print("\noverhead = median(client round trip − server-reported policy time); at 1 client it is the")
    print("per-request cost of transport, decode, adapter and encode (client packing excluded: pre-packed).")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
