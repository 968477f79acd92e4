"""Round-trip time of a teaching map through the coordinator, with the real protocol (zero copy).

Part 1 (this file so far): one array, default 4x1x256x832 float16 (a batch of 4 occlusion maps at
256x832), sent by peer A (DEALER) to the coordinator (ROUTER), which decodes and validates it
(``expected_arrays``) and re-encodes the decoded arrays without a copy:

- ``echo``:  A -> ROUTER -> A                  (one round trip)
- ``relay``: A -> ROUTER -> B -> ROUTER -> A   (the map goes to the peer it teaches and back:
                                                two relays, as in two steps' exchange)

The coordinator and peer B are separate processes; the time is measured in A around send, receive
and decode. Median (and p10/p90) over ``--iters`` after a few warm-up rounds, on ipc and tcp
loopback. Run: ``.venv/bin/python benchmarks/relay.py [--json out.json]``.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import pathlib
import shutil
import statistics
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import zmq  # noqa: E402

from coteach.runtime import protocol as P  # noqa: E402
from coteach.runtime.task import ArraySpec  # noqa: E402

TIMEOUT_MS = 10_000
ECHO, RELAY = 0, 1


def _socket(ctx: zmq.Context, kind: int, identity: bytes | None = None) -> zmq.Socket:
    sock = ctx.socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, TIMEOUT_MS)
    sock.setsockopt(zmq.SNDTIMEO, TIMEOUT_MS)
    if kind == zmq.ROUTER:
        sock.setsockopt(zmq.ROUTER_MANDATORY, 1)
    if identity is not None:
        sock.setsockopt(zmq.ROUTING_ID, identity)
    return sock


def coordinator(endpoint: str, spec: dict[str, ArraySpec], ready: mp.Event) -> None:
    """Relay loop: validate every MAPS, pass its arrays on as TEACH (no copy)."""
    ctx = zmq.Context()
    router = _socket(ctx, zmq.ROUTER)
    router.bind(endpoint)
    ready.set()
    mode = ECHO
    try:
        while True:
            sender, msg = P.recv_routed(router, expected_arrays=spec)
            if msg.kind == P.STOP:
                P.send(router, P.stop(msg.fields["reason"]), routing_id=b"B")
                break
            if msg.kind == P.PING:  # A sets the mode; B says hello
                mode = msg.fields["seq"] if sender == b"A" else mode
                P.send(router, P.pong(msg.fields["seq"]), routing_id=sender)
                continue
            to = sender if mode == ECHO else (b"B" if sender == b"A" else b"A")
            P.send(router, P.teach(msg.fields["incarnation"], msg.fields["step"], msg.arrays),
                   routing_id=to)
    finally:
        router.close()
        ctx.term()


def peer_b(endpoint: str, spec: dict[str, ArraySpec]) -> None:
    """Sends back, as its MAPS, whatever it is taught with."""
    ctx = zmq.Context()
    dealer = _socket(ctx, zmq.DEALER, b"B")
    dealer.connect(endpoint)
    P.send(dealer, P.ping(0))
    try:
        while True:
            msg = P.recv(dealer, expected_arrays=spec)
            if msg.kind == P.STOP:
                break
            if msg.kind == P.TEACH:
                P.send(dealer, P.maps(msg.fields["incarnation"], msg.fields["step"], msg.arrays))
    finally:
        dealer.close()
        ctx.term()


def measure(endpoint: str, array: np.ndarray, iters: int, warmup: int) -> dict[str, dict[str, float]]:
    spec = {"occ": ArraySpec(str(array.dtype), tuple(array.shape))}
    spawn = mp.get_context("spawn")
    ready = spawn.Event()
    coord = spawn.Process(target=coordinator, args=(endpoint, spec, ready), daemon=True)
    coord.start()
    if not ready.wait(30):
        raise RuntimeError("coordinator did not start")
    b = spawn.Process(target=peer_b, args=(endpoint, spec), daemon=True)
    b.start()
    ctx = zmq.Context()
    dealer = _socket(ctx, zmq.DEALER, b"A")
    dealer.connect(endpoint)
    results = {}
    try:
        time.sleep(0.5)  # let B's PING reach the coordinator before A's relay rounds need it
        for mode, name in ((ECHO, "echo"), (RELAY, "relay")):
            P.send(dealer, P.ping(mode))
            assert P.recv(dealer).kind == P.PONG
            times = []
            for i in range(warmup + iters):
                t0 = time.perf_counter()
                P.send(dealer, P.maps(0, i, {"occ": array}))
                msg = P.recv(dealer, expected_arrays=spec, allowed_kinds={P.TEACH})
                dt = time.perf_counter() - t0
                if i == 0:
                    assert np.array_equal(msg.arrays["occ"], array), "relayed array differs"
                assert msg.fields["step"] == i
                if i >= warmup:
                    times.append(dt * 1e3)
            q = statistics.quantiles(times, n=10)
            results[name] = {"median_ms": statistics.median(times), "p10_ms": q[0], "p90_ms": q[-1]}
        P.send(dealer, P.stop("benchmark done"))  # the coordinator passes it on to B
    finally:
        dealer.close()
        ctx.term()
        for proc in (coord, b):
            proc.join(10)
            if proc.is_alive():
                proc.terminate()
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", default="4,1,256,832")
    parser.add_argument("--dtypes", default="float16", help="comma-separated, e.g. float16,float32")
    parser.add_argument("--iters", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--transports", default="ipc,tcp")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args()
    shape = tuple(int(d) for d in args.shape.split(","))
    rundir = tempfile.mkdtemp(prefix="coteach-relay-")  # 0700: ipc sockets live here
    rows = []
    try:
        for dtype in args.dtypes.split(","):
            array = np.random.default_rng(0).random(shape).astype(dtype)
            for transport in args.transports.split(","):
                if transport == "ipc":
                    endpoint = f"ipc://{rundir}/relay-{dtype}.sock"
                else:
                    with zmq.Context() as c, c.socket(zmq.ROUTER) as s:  # find a free port
                        port = s.bind_to_random_port("tcp://127.0.0.1")
                    endpoint = f"tcp://127.0.0.1:{port}"
                res = measure(endpoint, array, args.iters, args.warmup)
                for pattern, r in res.items():
                    rows.append({"transport": transport, "dtype": dtype, "shape": list(shape),
                                 "mbytes": array.nbytes / 1e6, "pattern": pattern,
                                 "iters": args.iters, **r})
    finally:
        shutil.rmtree(rundir, ignore_errors=True)
    print(f"{'transport':9} {'dtype':8} {'MB':>6} {'pattern':7} {'median ms':>10} {'p10':>7} {'p90':>7}")
    for r in rows:
        print(f"{r['transport']:9} {r['dtype']:8} {r['mbytes']:6.2f} {r['pattern']:7} "
              f"{r['median_ms']:10.2f} {r['p10_ms']:7.2f} {r['p90_ms']:7.2f}")
    if args.json:
        meta = {"cpus": os.cpu_count(), "zmq": zmq.zmq_version(), "pyzmq": zmq.__version__}
        pathlib.Path(args.json).write_text(json.dumps({"meta": meta, "results": rows}, indent=2))


if __name__ == "__main__":
    main()
