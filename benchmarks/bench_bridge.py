"""Benchmark of the HTTP bridge (issue 15): query round trips per second, and training through
HTTP against in-process training of the same episodes.

1. Round trips: the built-in line as the client (one keep-alive connection,
   ``gantry_sb3.bridge.wire``) against a server in another process whose line thread answers
   every query with FIFO, so the figure is the transport's (STATE in, decision out). Also each
   side's CPU time per round trip and, as floors on this machine, the same client posting to a
   trivial FastAPI route and to a bare ASGI app on the same uvicorn, and a raw TCP ping-pong of
   a STATE-sized message.
2. Training: ``Trainer`` in-process, then the same config with the built-in client in another
   process driving it over HTTP; wall times, the slowdown, and whether metrics.csv is the same.

    python benchmarks/bench_bridge.py [--queries 3000] [--repeat 3] [--episodes 30] [--minutes 5]
        [--no-training]

Prints the machine's load average before and after: on a shared machine the figures move with it.
"""

from __future__ import annotations

import argparse
import csv
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PRESET = "exp2-restricted"


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


# ---------------------------------------------------------------------------------- servers
def serve_fifo(port: int) -> None:
    """The bridge's app over a line whose every loader FIFO answers (a child process)."""
    from gantry_sb3.bridge.app import create_app
    from gantry_sb3.bridge.serve import serve_episodes
    from gantry_sb3.bridge.server import HttpServer, bind
    from gantry_sb3.config.files import load_line_config
    from gantry_sb3.sim.controllers import FifoController
    from gantry_sb3.sim.external import ExternalLink

    link = ExternalLink(load_line_config(PRESET), timeout=60)
    HttpServer(create_app(link), bind("127.0.0.1", port)).start()
    print("ready", flush=True)
    serve_episodes(link, FifoController())


def serve_trivial(port: int) -> None:
    """A FastAPI route that answers a constant: the floor of the HTTP stack."""
    from fastapi import FastAPI

    from gantry_sb3.bridge.server import HttpServer, bind

    app = FastAPI()

    @app.post("/echo")
    async def echo(body: dict) -> dict:
        return {"action": 0, "name": "drive Conveyor_In"}

    HttpServer(app, bind("127.0.0.1", port)).start()
    print("ready", flush=True)
    threading.Event().wait()


def serve_asgi(port: int) -> None:
    """A bare ASGI app that answers a constant, on the bridge's uvicorn: the floor of the server."""
    from gantry_sb3.bridge.server import HttpServer, bind

    answer = b'{"action":0,"name":"drive Conveyor_In"}'
    start = {
        "type": "http.response.start",
        "status": 200,
        "headers": [
            (b"content-type", b"application/json"),
            (b"content-length", b"%d" % len(answer)),
        ],
    }

    async def app(scope: dict, receive: object, send: object) -> None:
        more = True
        while more:
            message = await receive()  # type: ignore[operator]
            more = message.get("more_body", False)
        await send(start)  # type: ignore[operator]
        await send({"type": "http.response.body", "body": answer})  # type: ignore[operator]

    HttpServer(app, bind("127.0.0.1", port)).start()
    print("ready", flush=True)
    threading.Event().wait()


def serve_echo(port: int) -> None:
    """Raw TCP: send back whatever arrives (one connection)."""
    import socket

    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.listen(1)
        print("ready", flush=True)
        conn, _ = s.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        while data := conn.recv(65536):
            conn.sendall(data)


def child(kind: str, port: int) -> subprocess.Popen[str]:
    p = subprocess.Popen(
        [sys.executable, __file__, f"--serve-{kind}", str(port)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    assert p.stdout is not None
    if p.stdout.readline().strip() != "ready":
        raise RuntimeError(f"the {kind} server did not start")
    return p


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ---------------------------------------------------------------------------------- 1. queries
def round_trips(queries: int, repeat: int = 3) -> None:
    import json

    from gantry_sb3.bridge.client import BuiltinLineClient
    from gantry_sb3.bridge.wire import Connection
    from gantry_sb3.config.files import load_line_config

    line = load_line_config(PRESET)
    port = free_port()
    server = child("fifo", port)
    try:
        with BuiltinLineClient(f"http://127.0.0.1:{port}", line) as client:
            client.run(episodes=1, minutes=5, seed=0)  # warm-up: imports, connection
            rates, seed = [], 1
            for _ in range(repeat):
                done = 0
                t0, c0, s0 = time.perf_counter(), time.process_time(), cpu_seconds(server.pid)
                while done < queries:
                    done += client.run_episode(minutes=20, seed=seed).queries
                    seed += 1
                wall = time.perf_counter() - t0
                client_cpu, server_cpu = time.process_time() - c0, cpu_seconds(server.pid) - s0
                rates.append(done / wall)
                print(
                    f"bridge round trips: {done} queries in {wall:.2f} s = {done / wall:.0f}/s; "
                    f"CPU per round trip: client {1e6 * client_cpu / done:.0f} us (built-in line, "
                    f"STATE, HTTP), server {1e6 * server_cpu / done:.0f} us (HTTP, checks, line "
                    f"thread, FIFO); load {load()}"
                )
    finally:
        server.kill()
        server.wait()
    if repeat > 1:
        print(f"bridge round trips, median of {repeat}: {sorted(rates)[repeat // 2]:.0f}/s")
    body = json.dumps({"episode": "x", "loader": 0, "time": 0.0, "last_outcome": "none"})
    for kind, what in (("trivial", "trivial FastAPI route"), ("asgi", "bare ASGI app, uvicorn")):
        port = free_port()
        server = child(kind, port)
        try:
            http = Connection(f"http://127.0.0.1:{port}")
            for _ in range(50):
                http.request("POST", "/echo", body.encode())
            n = min(queries, 2000)
            t0, c0, s0 = time.perf_counter(), time.process_time(), cpu_seconds(server.pid)
            for _ in range(n):
                json.loads(http.request("POST", "/echo", body.encode())[2])
            wall = time.perf_counter() - t0
            client_cpu, server_cpu = time.process_time() - c0, cpu_seconds(server.pid) - s0
            http.close()
        finally:
            server.kill()
            server.wait()
        print(
            f"stack floor ({what}, same client): {n / wall:.0f}/s; CPU per round trip: client "
            f"{1e6 * client_cpu / n:.0f} us, server {1e6 * server_cpu / n:.0f} us"
        )
    import socket

    port = free_port()
    server = child("echo", port)
    try:
        with socket.create_connection(("127.0.0.1", port)) as conn:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            message, n = b"x" * 1000, 20 * queries
            t0 = time.perf_counter()
            for _ in range(n):
                conn.sendall(message)
                got = 0
                while got < len(message):
                    got += len(conn.recv(65536))
            wall = time.perf_counter() - t0
    finally:
        server.kill()
        server.wait()
    print(f"loopback floor (raw TCP ping-pong of 1000 bytes): {n / wall:.0f}/s")


# ---------------------------------------------------------------------------------- 2. training
def training(episodes: int, minutes: float) -> None:
    from gantry_sb3.bridge.app import create_app
    from gantry_sb3.bridge.server import HttpServer, bind
    from gantry_sb3.config.run import load_run_config
    from gantry_sb3.learning.rundir import RunDirectory
    from gantry_sb3.learning.trainer import Trainer
    from gantry_sb3.sim.external import ExternalLink

    over = {
        "env": {"episode_minutes": minutes},
        "training": {"episodes": episodes, "seed": 0},
        "agent": {"learning_starts": 1000},
    }
    cfg = load_run_config(PRESET, None, over)
    tmp = Path(tempfile.mkdtemp(prefix="bench_bridge_"))

    def rows(run: RunDirectory) -> list[dict[str, str]]:
        with open(run.metrics_path) as f:
            return [{k: v for k, v in r.items() if k != "wall_seconds"} for r in csv.DictReader(f)]

    a = RunDirectory(tmp / "in_process")
    a.create(overwrite=False, config_text=cfg.to_yaml())
    t0, c0 = time.perf_counter(), time.process_time()
    Trainer(cfg, a).run()
    in_process, in_process_cpu = time.perf_counter() - t0, time.process_time() - c0

    b = RunDirectory(tmp / "http")
    b.create(overwrite=False, config_text=cfg.to_yaml())
    link = ExternalLink(cfg.line, timeout=60, episode_seconds=cfg.env.episode_seconds)
    trainer = Trainer(cfg, b, external=link)
    http = HttpServer(create_app(link), bind("127.0.0.1", 0)).start()
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0, c0 = time.perf_counter(), time.process_time()
    client = subprocess.Popen(
        [sys.executable, "-m", "gantry_sb3.bridge.client", "--url", http.url, "-p", PRESET],
        stdout=subprocess.DEVNULL,
        cwd=ROOT,
    )
    try:
        trainer.run()
    finally:
        link.close()
        http.stop()
        client.wait(60)
    over_http, server_cpu = time.perf_counter() - t0, time.process_time() - c0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    client_cpu = after.ru_utime + after.ru_stime - children.ru_utime - children.ru_stime
    same = rows(a) == rows(b)
    decisions = sum(
        int(r["actions_0"]) + int(r["actions_1"]) for r in rows(a)
    )  # one query per decision
    t0 = time.perf_counter()  # the client's start alone: Python and its imports
    subprocess.run([sys.executable, "-c", "import gantry_sb3.bridge.client"], check=True, cwd=ROOT)
    start = time.perf_counter() - t0
    print(
        f"training {episodes} episodes of {minutes:g} min ({decisions} decisions): in-process "
        f"{in_process:.1f} s, over HTTP {over_http:.1f} s (client start included) = "
        f"{over_http / in_process:.2f}x; without the client's start ({start:.1f} s) "
        f"{(over_http - start) / in_process:.2f}x; metrics.csv the same: {same}"
    )
    print(
        f"training CPU time (steadier than wall time on a shared machine): in-process "
        f"{in_process_cpu:.1f} s, over HTTP {server_cpu + client_cpu:.1f} s (server "
        f"{server_cpu:.1f} s + client {client_cpu:.1f} s, its start included) = "
        f"{(server_cpu + client_cpu) / in_process_cpu:.2f}x"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--queries", type=int, default=3000)
    p.add_argument("--repeat", type=int, default=3, help="round-trip measurements (median)")
    p.add_argument("--no-training", action="store_true", help="round trips only")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--minutes", type=float, default=5.0)
    p.add_argument("--serve-fifo", type=int, help=argparse.SUPPRESS)
    p.add_argument("--serve-trivial", type=int, help=argparse.SUPPRESS)
    p.add_argument("--serve-asgi", type=int, help=argparse.SUPPRESS)
    p.add_argument("--serve-echo", type=int, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.serve_fifo:
        serve_fifo(args.serve_fifo)
        return
    if args.serve_trivial:
        serve_trivial(args.serve_trivial)
        return
    if args.serve_asgi:
        serve_asgi(args.serve_asgi)
        return
    if args.serve_echo:
        serve_echo(args.serve_echo)
        return
    print(f"load average before: {load()} ({os.cpu_count()} CPUs)")
    round_trips(args.queries, args.repeat)
    if not args.no_training:
        training(args.episodes, args.minutes)
    print(f"load average after: {load()}")


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
