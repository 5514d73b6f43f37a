"""Fault-injection soak: the daemon in its own process, through its real drivers, against the
three wire-level simulators, while everything an operator, a script or the hardware can throw
at it arrives on a schedule.

    python benchmarks/soak_faults.py [--minutes 10] [--seed 0] [--realtime-priority N] [--json]

This process serves the simulators (servo bus and glove on ptys, Trigno SDK server on
loopback), driven by one virtual person, and starts `bento-lfd run --mode learn` pointed at
them, recording every stream. Meanwhile:

* a client process sends random and malformed status-socket requests at 50/s (status,
  clear_faults, bogus modes, garbage bytes, 5,000-digit integers, 30,000-deep arrays, lines
  over the 64 KiB limit, unknown commands, non-objects), each on its own connection, and
  counts every request that got no reply;
* every 10 s a SIGHUP, the configuration file alternating valid (a new elbow gain), invalid
  (a deadband of 1) and widening (a higher velocity bound, which a running daemon refuses);
* every 15 s a mode switch (learn, record, deploy in turn) over the status socket;
* every 60 s a device disconnect (the servo bus's adapter unplugged for a second, the Trigno
  server dropping every connection mid-frame, the glove unplugged for a second, in turn).

It reports the four goals of the issue: ticks later than 5 ms (0), non-zero commands sent
while a fault was latched or data was stale (0), requests without a reply (0), tick rows
lost from the recording (0); and what was injected. `run_soak()` is the same check for the
test suite, on a shorter, faster schedule. `--realtime-priority N` runs the daemon at
SCHED_FIFO priority N with its memory locked, as the systemd unit permits on a prosthesis.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from daemon.config import Config, dump_toml, from_mapping  # noqa: E402
from daemon.devices.simulated import WireSimulators  # noqa: E402


@dataclass(frozen=True)
class Schedule:
    seconds: float
    requests_hz: float = 50.0
    reload_every_s: float = 10.0
    mode_every_s: float = 15.0
    disconnect_every_s: float = 60.0


@dataclass
class Injected:
    reloads: list[str] = field(default_factory=list)
    modes: list[dict[str, Any]] = field(default_factory=list)
    disconnects: list[str] = field(default_factory=list)
    times: list[tuple[float, str]] = field(default_factory=list)  # (monotonic, what)


# -- the request client (its own process, so that its work never shares a GIL with the
#    simulators) -------------------------------------------------------------------------

def _request(rng: random.Random) -> bytes:
    kind = rng.randrange(12)
    if kind <= 3:
        return b'{"cmd": "status"}\n'
    if kind == 4:
        return b'{"cmd": "clear_faults"}\n'
    if kind == 5:
        bogus = rng.choice(["fly", "", 7, None])
        return json.dumps({"cmd": "mode", "mode": bogus}).encode() + b"\n"
    if kind == 6:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))).replace(
            b"\n", b"") + b"\n"
    if kind == 7:
        return b'{"cmd": "status", "n": ' + b"9" * 5000 + b"}\n"
    if kind == 8:
        return b"[" * 30000 + b"]" * 30000 + b"\n"
    if kind == 9:
        return b'{"cmd": "status", "pad": "' + b"x" * 70000 + b'"}\n'  # over the limit
    if kind == 10:
        return b'{"cmd": "reboot"}\n'
    return rng.choice([b"[1, 2]\n", b'"status"\n', b"null\n", b'{"cmd": 3}\n'])


def client_main(path: str, seconds: float, hz: float, seed: int) -> None:
    """Send requests until `seconds` have passed; print {"sent", "replied", "unanswered"}."""
    rng = random.Random(seed)
    sent = replied = 0
    unanswered: list[str] = []
    t0 = time.monotonic()
    k = 0
    while True:
        due = t0 + k / hz
        now = time.monotonic()
        if now - t0 >= seconds:
            break
        if due > now:
            time.sleep(due - now)
        k += 1
        line = _request(rng)
        sent += 1
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.settimeout(10.0)
                s.connect(path)
                s.sendall(line)
                buf = b""
                while not buf.endswith(b"\n"):
                    chunk = s.recv(65536)
                    if not chunk:
                        break
                    buf += chunk
            reply = json.loads(buf)
            if isinstance(reply, dict) and "ok" in reply:
                replied += 1
            else:
                unanswered.append(f"odd reply {buf[:80]!r}")
        except (OSError, ValueError) as exc:
            unanswered.append(f"{line[:40]!r}: {type(exc).__name__}: {exc}")
    print(json.dumps({"sent": sent, "replied": replied, "unanswered": len(unanswered),
                      "examples": unanswered[:5]}))


# -- the soak -----------------------------------------------------------------------------

def _config_text(base: Config, variant: str) -> str:
    if variant == "invalid":  # a deadband of 1: refused at load (no Config can hold it)
        return dump_toml(base).replace("deadband = 0.05", "deadband = 1.0", 1)
    if variant == "valid":
        table: dict[str, Any] = {"elbow": {"gain": 1.8}}
    else:  # widening: a higher velocity bound than the running one, refused at run time
        table = {"safety": {"max_velocity": 2.0}}
    return dump_toml(from_mapping(table, base=base))


async def _query(path: Path, request: dict[str, Any]) -> dict[str, Any]:
    from daemon.app.status_client import StatusUnavailable, query

    try:
        return await query(path, request, timeout=10.0)
    except StatusUnavailable as exc:
        return {"ok": False, "error": str(exc), "unanswered": True}


async def _wait_for_socket(path: Path, proc: subprocess.Popen[str], timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise SystemExit(f"the daemon exited {proc.returncode}")
        if path.exists():
            reply = await _query(path, {"cmd": "status"})
            if reply.get("ok") and reply.get("ticks", {}).get("ticks", 0) > 0:
                return
        await asyncio.sleep(0.1)
    raise SystemExit("the daemon did not answer on its status socket in time")


async def _inject(sched: Schedule, sims: WireSimulators, proc: subprocess.Popen[str],
                  cfg_path: Path, base: Config, sock: Path, injected: Injected) -> None:
    t0 = time.monotonic()
    variants = ["valid", "invalid", "widening"]
    modes = ["record", "deploy", "learn"]
    unplugs = ["arm", "emg", "glove"]
    nr = nm = nd = 1
    while (elapsed := time.monotonic() - t0) < sched.seconds:
        if elapsed >= nr * sched.reload_every_s:
            variant = variants[(nr - 1) % 3]
            cfg_path.write_text(_config_text(base, variant))
            proc.send_signal(signal.SIGHUP)
            injected.reloads.append(variant)
            injected.times.append((time.monotonic(), f"SIGHUP {variant}"))
            nr += 1
        if elapsed >= nm * sched.mode_every_s:
            mode = modes[(nm - 1) % 3]
            injected.times.append((time.monotonic(), f"mode {mode}"))
            reply = await _query(sock, {"cmd": "mode", "mode": mode})
            injected.modes.append({"mode": mode, "result": reply.get("result"),
                                   "error": reply.get("error")})
            nm += 1
        if elapsed >= nd * sched.disconnect_every_s:
            device = unplugs[(nd - 1) % 3]
            injected.times.append((time.monotonic(), f"disconnect {device}"))
            if device == "arm":
                sims.servo.unplug()
                await asyncio.sleep(1.0)
                sims.servo.replug()
            elif device == "emg":
                await sims.trigno.disconnect()
            else:
                sims.glove.unplug()
                await asyncio.sleep(1.0)
                sims.glove.replug()
            injected.disconnects.append(device)
            nd += 1
        await asyncio.sleep(0.05)


def _late_ticks(session: Any, injected: Injected, threshold_s: float = 0.005
                ) -> list[str]:
    """Each tick at least `threshold_s` late, with the injection just before it (the
    session clock starts at the manifest's monotonic time, the same clock as ours)."""
    import numpy as np

    t = session.streams["tick"]
    t0 = session.manifest.get("created", {}).get("monotonic")
    out = []
    for k in np.flatnonzero(t["lateness_s"] >= threshold_s):
        when = float(t["t"][k])
        before = [(when - (m - t0), what) for m, what in injected.times
                  if t0 is not None and m - t0 <= when]
        cause = f", {before[-1][0]:.2f} s after {before[-1][1]}" if before else ""
        out.append(f"t = {when:.2f} s: {t['lateness_s'][k] * 1e3:.1f} ms late{cause}")
    return out


def _check_recording(rec: Path, cfg: Config, summary: dict[str, Any],
                     injected: Injected) -> dict[str, Any]:
    import numpy as np

    from daemon.recording.reader import read_session

    session = read_session(rec)
    t = session.streams["tick"]
    names = cfg.arm.joints.names()
    out = np.stack([t[f"cmd_out_{j}"] for j in names], axis=1)
    moving = np.any(out != 0.0, axis=1)
    s = cfg.safety
    faulted = t["faulted"].astype(bool)
    arm_stale = ~(t["arm_age_s"] <= s.arm_stale_s)
    elbow = names.index("elbow")
    emg_stale = ~(t["emg_age_s"] <= s.emg_stale_s)
    ticks_run = summary["ticks"]
    rows = len(t) - 1  # the last row is the stop sent at shutdown
    return {
        "rows": rows,
        "ticks_run": ticks_run,
        "rows_lost": ticks_run - rows,
        "moving_while_faulted": int(np.count_nonzero(moving & faulted)),
        "moving_on_stale_arm": int(np.count_nonzero(moving & arm_stale)),
        "elbow_moving_on_stale_emg": int(np.count_nonzero((out[:, elbow] != 0) & emg_stale)),
        "faulted_ticks": int(np.count_nonzero(faulted)),
        "stream_damage": {n: len(r.damage) for n, r in session.reports.items() if r.damage},
        "late_ticks": _late_ticks(session, injected),
        "events": {k: sum(1 for e in session.events if e["kind"] == k)
                   for k in sorted({e["kind"] for e in session.events})},
    }


async def _soak_config(sims: WireSimulators, tmp: Path) -> tuple[Config, Path]:
    """The wire-level simulators started, and the daemon's config file pointing at them
    through the ptys' stable links (which survive a simulated unplug)."""
    import dataclasses

    cfg = await sims.start()
    cfg = dataclasses.replace(cfg, arm=dataclasses.replace(cfg.arm, port=str(tmp / "arm")),
                              glove=dataclasses.replace(cfg.glove, port=str(tmp / "glove")))
    cfg_path = tmp / "soak.toml"
    cfg_path.write_text(dump_toml(cfg))
    return cfg, cfg_path


def _start_daemon(cfg_path: Path, tmp: Path) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("RUNTIME_DIRECTORY",
                                                            "NOTIFY_SOCKET")}
    return subprocess.Popen([sys.executable, "-m", "daemon.app.cli", "run", "--config",
                             str(cfg_path), "--mode", "learn", "--record", str(tmp / "rec"),
                             "--weights", str(tmp / "w.npz"), "--json"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


async def _soak(sched: Schedule, tmp: Path, seed: int, priority: int = 0) -> dict[str, Any]:
    # The simulated person cannot follow calibration cues from another process: its levels
    # are emg.rest/emg.mvc (the defaults), used as they stand.
    base = from_mapping({"daemon": {"state_dir": str(tmp / "state"),
                                    "realtime_priority": priority,
                                    "lock_memory": priority > 0},
                         "safety": {"max_velocity": 1.5},
                         "emg": {"uncalibrated": True},
                         "policy": {"checkpoint_s": 30.0}})
    sims = WireSimulators(base, seed, arm_link=tmp / "arm", glove_link=tmp / "glove")
    cfg, cfg_path = await _soak_config(sims, tmp)
    sock = tmp / "state" / "status.sock"
    proc = _start_daemon(cfg_path, tmp)
    # Read the daemon's log all the time, as journald does (a pipe nobody reads fills up).
    log_lines: list[str] = []
    assert proc.stderr is not None
    drain = threading.Thread(target=lambda: log_lines.extend(proc.stderr), daemon=True)
    drain.start()
    injected = Injected()
    client = None
    try:
        await _wait_for_socket(sock, proc, 120.0)
        client = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--client",
                                   str(sock), "--seconds", str(sched.seconds), "--hz",
                                   str(sched.requests_hz), "--seed", str(seed)],
                                  cwd=ROOT, stdout=subprocess.PIPE, text=True)
        await _inject(sched, sims, proc, cfg_path, cfg, sock, injected)
        client_out, _ = await asyncio.to_thread(client.communicate, timeout=120)
        proc.send_signal(signal.SIGTERM)
        out = (await asyncio.to_thread(proc.communicate, timeout=60))[0]
        await asyncio.to_thread(drain.join, 10)
    finally:
        for p in (client, proc):
            if p is not None and p.poll() is None:
                p.kill()
        await sims.stop()
    return _soak_result(sched, proc, out, "".join(log_lines), client_out, injected, tmp, cfg)


def _soak_result(sched: Schedule, proc: subprocess.Popen[str], out: str, err: str,
                 client_out: str, injected: Injected, tmp: Path, cfg: Config) -> dict[str, Any]:
    import dataclasses

    if proc.returncode != 0 or not out.strip():
        raise SystemExit(f"the daemon exited {proc.returncode}:\n{err[-4000:]}")
    summary = json.loads(out)
    requests = json.loads(client_out)
    mode_unanswered = sum(1 for m in injected.modes if m["result"] is None)
    return {
        "seconds": sched.seconds,
        "summary": summary,
        "requests": requests,
        "injected": dataclasses.asdict(injected),
        "recording": _check_recording(tmp / "rec", cfg, summary, injected),
        "late_ticks": summary["late"],
        "unanswered": requests["unanswered"] + mode_unanswered,
        "tracebacks": err.count("Traceback"),
        "log_lines": err.count("\n"),
    }


def run_soak(sched: Schedule, seed: int = 0, priority: int = 0) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bento-soak-") as tmp:
        return asyncio.run(_soak(sched, Path(tmp), seed, priority))


def _report(r: dict[str, Any]) -> bool:
    s, rec = r["summary"], r["recording"]
    lat = s["lateness_ms"]
    inj = r["injected"]
    print(f"soak: {r['seconds'] / 60:g} min, learn mode, daemon in its own process through "
          f"its real drivers, scheduler {r.get('scheduler', 'normal')}; {s['ticks']} ticks")
    print(f"injected: {r['requests']['sent']} status requests (random and malformed), "
          f"{len(inj['reloads'])} SIGHUPs ({', '.join(sorted(set(inj['reloads'])))}), "
          f"{len(inj['modes'])} mode switches "
          f"({', '.join(str(m['result']) for m in inj['modes'])}), "
          f"{len(inj['disconnects'])} device disconnects ({', '.join(inj['disconnects'])})")
    print(f"tick lateness: p50 {lat['p50']:.3f} ms, p99 {lat['p99']:.3f} ms, max "
          f"{lat['max']:.1f} ms; skipped {s['skipped']}; missed arm reads "
          f"{s['arm_missed_reads']}; faults {len(s['faults'])}; faulted ticks "
          f"{rec['faulted_ticks']}")
    goals = {
        "ticks later than 5 ms": r["late_ticks"],
        "non-zero commands while faulted or stale": rec["moving_while_faulted"]
        + rec["moving_on_stale_arm"] + rec["elbow_moving_on_stale_emg"],
        "requests without a reply": r["unanswered"],
        "tick rows lost from the recording": rec["rows_lost"],
    }
    for name, value in goals.items():
        print(f"  {name:<42} {value:>6}   (goal 0)")
    for line in rec["late_ticks"]:
        print(f"  late: {line}")
    if r["requests"]["examples"]:
        print("  unanswered, e.g.:", r["requests"]["examples"])
    print(f"events: {rec['events']}; stream damage: {rec['stream_damage'] or 'none'}; "
          f"tracebacks in the log: {r['tracebacks']}")
    return all(v == 0 for v in goals.values())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--realtime-priority", type=int, default=0, metavar="N",
                    help="SCHED_FIFO priority 1-99 for the daemon, memory locked (0: normal)")
    ap.add_argument("--client", metavar="SOCKET", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--hz", type=float, default=50.0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.client:
        client_main(args.client, args.seconds, args.hz, args.seed)
        return 0
    from benchmarks._machine import describe

    print(describe())
    result = run_soak(Schedule(args.minutes * 60.0), args.seed, args.realtime_priority)
    result["scheduler"] = (f"SCHED_FIFO {args.realtime_priority}" if args.realtime_priority
                           else "normal")
    if args.json:
        print(json.dumps(result, indent=1, default=str))
    return 0 if _report(result) else 1


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())
