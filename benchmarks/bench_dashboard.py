"""Live streams against the tick: the daemon on simulated devices while `bento-lfd dashboard`
streams from it to a page that has stalled, and 20 more status-socket subscribers read.

    python benchmarks/bench_dashboard.py [--minutes 2] [--subscribers 20] [--mode learn]
                                         [--loop uvloop|asyncio] [--realtime-priority N]

The daemon runs in this process on the in-process simulated devices (learning online with
the 3 learners by default, the heaviest tick), as benchmarks/bench_daemon.py runs it. Two
other processes load it as a clinic would: `bento-lfd dashboard` (subscribed at 20 Hz), with a
WebSocket page connected to it that never reads; and a client process holding `--subscribers`
status-socket streams at 20 Hz that read every frame, plus one at 50 Hz that never reads (it
loses frames and is disconnected after the socket's 30 s idle time).

Prints tick lateness p50/p99/max, overruns and skipped ticks from the daemon's own
measurements, the status socket's frames built, sent and dropped (and by whom), what became
of the stalled page, and the machine. Targets (issue 15): lateness p99 <= 1 ms and max <= 5 ms,
0 overruns, and no frame lost by a subscriber that reads.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

if TYPE_CHECKING:
    from daemon.config import Config
    from daemon.core.runtime import Daemon

ROOT = Path(__file__).resolve().parents[1]
_HEAD = re.compile(rb'\{"seq":(\d+),"dropped":(\d+)')


# -- the client process: subscribers and the stalled page -------------------------------------

async def _reader(path: str, hz: float, out: dict[str, int]) -> None:
    """One subscriber reading every frame; `out` counts frames and the ones it lost."""
    reader, writer = await asyncio.open_unix_connection(path, limit=1 << 20)
    writer.write(json.dumps({"cmd": "subscribe", "hz": hz}).encode() + b"\n")
    ack = json.loads(await reader.readline())
    if not ack.get("ok"):
        raise SystemExit(f"subscribe refused: {ack}")
    with contextlib.suppress(asyncio.CancelledError, ConnectionError):
        while line := await reader.readline():
            m = _HEAD.match(line)
            if m:
                out["frames"] += 1
                out["lost"] = int(m.group(2))
    writer.close()


def _stalled_subscriber(path: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(path)
    s.sendall(b'{"cmd": "subscribe", "hz": 50}\n')
    return s


def _stalled_page(url: str) -> socket.socket:
    """A WebSocket to the dashboard that completes its handshake, then never reads."""
    host, port = url.split("//", 1)[1].strip("/").rsplit(":", 1)
    s = socket.create_connection((host, int(port)))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET /ws HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
               f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
               f"Sec-WebSocket-Version: 13\r\nOrigin: http://{host}:{port}\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    if not head.startswith(b"HTTP/1.1 101"):
        raise SystemExit(f"the dashboard refused the page: {head[:80]!r}")
    return s


def _closed_by_peer(s: socket.socket) -> bool:
    """Whether the other end has closed `s`: read what it had sent until the end of the
    stream, or until nothing more comes for a second (still open)."""
    s.settimeout(1.0)
    try:
        while s.recv(1 << 16):
            pass
        return True  # end of stream
    except TimeoutError:
        return False
    except ConnectionError:
        return True


async def _clients(path: str, url: str, n: int, seconds: float) -> dict[str, Any]:
    """Wait for the daemon's socket (started after this process, so that its start-up is not
    measured), then hold the streams for `seconds`."""
    print("ready", flush=True)
    while not os.path.exists(path):
        await asyncio.sleep(0.1)
    await asyncio.sleep(2.0)  # the daemon's start-up; the dashboard connects meanwhile
    page = _stalled_page(url)
    stalled = _stalled_subscriber(path)
    counts = [{"frames": 0, "lost": 0} for _ in range(n)]
    tasks = [asyncio.create_task(_reader(path, 20.0, c)) for c in counts]
    await asyncio.sleep(seconds)
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    out = {"frames": [c["frames"] for c in counts], "lost": [c["lost"] for c in counts],
           "page_closed": _closed_by_peer(page), "stalled_closed": _closed_by_peer(stalled)}
    page.close()
    stalled.close()
    return out


# -- the daemon and the dashboard ---------------------------------------------------------

def _config(tmp: Path, args: argparse.Namespace) -> Config:
    from daemon.config import from_mapping

    table: dict[str, Any] = {"daemon": {"state_dir": str(tmp), "event_loop": args.loop,
                                        "realtime_priority": args.realtime_priority,
                                        "lock_memory": args.realtime_priority > 0}}
    if args.mode == "learn":
        table["learning"] = {"learner": "online"}  # the per-tick learners, in this process
    return from_mapping(table)


def _start_dashboard(config: Path) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen([sys.executable, "-m", "daemon.app.cli", "dashboard", "--config",
                             str(config), "--listen", "127.0.0.1:0"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line.startswith("dashboard: http://"):
        raise SystemExit(f"bento-lfd dashboard did not start: {line!r}")
    return proc, line.split(" ", 1)[1].strip()


def _start_clients(path: Path, url: str, n: int, seconds: float) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, __file__, "--clients", str(path), url, str(n),
                             str(seconds)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    if proc.stdout.readline().strip() != "ready":
        raise SystemExit("the client process did not start")
    return proc


def _time_pushes(daemon: Daemon) -> list[float]:
    """Measure each push (one snapshot, written to every subscriber due): the loop time the
    streams take from the tick."""
    assert daemon._status_server is not None
    streams = daemon._status_server._streams
    assert streams is not None
    took: list[float] = []
    push = streams.push

    def timed(due: Any, now: float) -> None:
        t = time.perf_counter()
        push(due, now)
        took.append(time.perf_counter() - t)

    streams.push = timed  # type: ignore[method-assign]
    return took


async def _session(daemon: Daemon, cfg_file: Path, args: argparse.Namespace
                   ) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Run the daemon for --minutes with the dashboard and the clients on it (both started
    first: they wait for the daemon)."""
    from daemon.core.startup import state_dir
    from daemon.core.status_server import resolve_socket_path

    run_s = args.minutes * 60
    sock = resolve_socket_path(daemon.cfg.daemon.status_socket, state_dir(daemon.cfg))
    dash, url = await asyncio.to_thread(_start_dashboard, cfg_file)
    clients = await asyncio.to_thread(_start_clients, sock, url, args.subscribers,
                                      run_s - 10.0)
    await asyncio.sleep(1.0)
    task = asyncio.create_task(daemon.run())
    while daemon._status_server is None or not daemon._status_server.serving:
        await asyncio.sleep(0.05)
    pushes = _time_pushes(daemon)
    try:
        await asyncio.sleep(run_s - 5.0)
        out, _ = await asyncio.to_thread(clients.communicate, None, 60)
        stats = daemon._status_server.subscription_stats()
        ms = sorted(t * 1e3 for t in pushes)
        stats["push_ms"] = (ms[len(ms) // 2], ms[int(0.99 * (len(ms) - 1))], ms[-1])
    finally:
        dash.terminate()
        await asyncio.to_thread(dash.wait, 10)
        daemon.request_stop()
        summary = (await task).as_dict()
    return summary, stats, json.loads(out)


def _print(s: dict[str, Any], stats: dict[str, Any], c: dict[str, Any],
           args: argparse.Namespace) -> bool:
    lat = s["lateness_ms"]
    print(f"run: {args.minutes:g} min, mode {args.mode}, loop {args.loop}, scheduler "
          + (f"SCHED_FIFO {args.realtime_priority}" if args.realtime_priority else "normal")
          + f"; {s['ticks']} ticks of 40 ms")
    print(f"tick lateness     : p50 {lat['p50']:.3f} ms, p99 {lat['p99']:.3f} ms, "
          f"max {lat['max']:.3f} ms; overruns {s['overruns']}; skipped {s['skipped']}; "
          f"ticks >= 5 ms late {s['late']}")
    frames, lost = c["frames"], c["lost"]
    took = f" took {min(frames)}-{max(frames)} frames each and lost {sum(lost)}" if frames else ""
    print(f"status socket     : {len(frames)} reading subscribers at 20 Hz{took}; the "
          f"dashboard's stream at 20 Hz; 1 subscriber at 50 Hz that never reads")
    print(f"frames            : built {stats['frames_built']}, sent {stats['frames_sent']}, "
          f"dropped {stats['frames_dropped']} (the stalled subscriber's); stalled "
          f"subscribers disconnected {stats['stalled_closed']}"
          f"{' (seen closed by the client)' if c['stalled_closed'] else ''}")
    p50, p99, top = stats["push_ms"]
    print(f"one push (snapshot + writes to all due): p50 {p50:.3f} ms, p99 {p99:.3f} ms, "
          f"max {top:.3f} ms")
    print("stalled page      : " + ("disconnected by the dashboard" if c["page_closed"]
                                    else "still connected at the end"))
    e2c = s["emg_to_command_ms"]
    print(f"EMG sample -> servo command: p50 {e2c['p50_ms']:.2f} ms, p99 {e2c['p99_ms']:.2f} ms")
    ok = lat["p99"] <= 1.0 and lat["max"] <= 5.0 and s["overruns"] == 0 and sum(lost) == 0
    print(f"targets (p99 <= 1 ms, max <= 5 ms, no overrun, no frame lost by a reader): "
          f"{'met' if ok else 'NOT met'}")
    return ok


def main() -> int:
    if len(sys.argv) == 6 and sys.argv[1] == "--clients":  # the client process
        _, _, path, url, n, seconds = sys.argv
        print(json.dumps(asyncio.run(_clients(path, url, int(n), float(seconds)))))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=2.0)
    ap.add_argument("--subscribers", type=int, default=20)
    ap.add_argument("--mode", default="learn", choices=["record", "learn"])
    ap.add_argument("--loop", default="uvloop", choices=["uvloop", "asyncio"])
    ap.add_argument("--realtime-priority", type=int, default=0, metavar="N",
                    help="SCHED_FIFO priority 1-99 with memory locked (0: normal scheduler)")
    args = ap.parse_args()
    if args.minutes * 60 < 30:
        ap.error("--minutes: at least 0.5")
    from benchmarks._machine import describe
    from daemon.config import dump_toml
    from daemon.core.controller import Mode
    from daemon.core.runtime import Daemon
    from daemon.core.startup import RunOptions
    from daemon.devices.registry import Devices
    from daemon.devices.simulated import person_for
    from drivers.sim.fakes import fakes_from_config

    print(describe())
    print(f"load average at the start: {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        cfg = _config(tmp, args)
        cfg_file = tmp / "config.toml"
        cfg_file.write_text(dump_toml(cfg, ["bench_dashboard"]))
        devices = Devices(*fakes_from_config(cfg, person_for(cfg, 0)))
        daemon = Daemon(cfg, devices, RunOptions(mode=Mode(args.mode), weights=tmp / "w.npz"))
        factory = None
        if args.loop == "uvloop":
            import uvloop

            factory = uvloop.new_event_loop
        started = time.monotonic()
        with asyncio.Runner(loop_factory=factory) as runner:
            summary, stats, clients = runner.run(_session(daemon, cfg_file, args))
    print(f"(wall time {time.monotonic() - started:.0f} s; load average at the end "
          f"{os.getloadavg()[0]:.2f})")
    return 0 if _print(summary, stats, clients, args) else 1


if __name__ == "__main__":
    sys.exit(main())
