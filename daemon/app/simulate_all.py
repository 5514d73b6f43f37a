"""`bento-lfd simulate all`: the whole simulated rig in one process, for a daemon in another.

Serves the three wire-level simulators of `daemon.devices.simulated.WireSimulators`, driven by one
virtual person (`--seed`) from one start time, the person watching the simulated elbow:

* the Bento Arm's servo bus on a pseudo-terminal (Dynamixel protocol and baud from `[arm]`),
* the Delsys Trigno SDK server on loopback TCP (sensor slots and port set from `[emg]`),
* the CyberGlove on a pseudo-terminal (sensor count from `[glove]`).

It prints where each is served, one line each (`arm: PATH`, `emg: HOST command N emg N aux
N`, `glove: PATH`), then serves until SIGINT or SIGTERM, stops every simulator and exits 0.
`--config-out FILE` writes the configuration that points the real drivers at them — the base
configuration with `[arm] driver = "dynamixel"`, `[emg] driver = "trigno"` and `[glove]
driver = "cyberglove"` and their ports, and `[emg] uncalibrated = true` unless it names a
calibration (the simulated person's EMG levels are the `emg.rest`/`emg.mvc` defaults) —
atomically, once all three are up, and removes it again when they stop, so the file exists
exactly while they serve:

    bento-lfd simulate all --config-out /tmp/sim.toml            # terminal 1
    bento-lfd run --config /tmp/sim.toml --duration 10 --json     # terminal 2

The Trigno server listens on ephemeral ports unless `--emg-ports config` asks for the
configuration's `[emg]` ports (by default the SDK's fixed 50040/50043/50044, often taken on
a shared machine); the written configuration carries the real ports either way, and the
arm's reply-timeout margin raised to `daemon.devices.simulated.SIM_TIMEOUT_MARGIN_S` (the servo
simulator is a Python thread, slower to answer than a servo). `--link-dir DIR` also serves
the ptys as DIR/arm and DIR/glove, paths that stay the same from run to run.

`follow_cues` (the demo's calibration) has the person follow the cue lines read from stdin,
as `python -m drivers.sim.trigno.server --follow-cues` does: the lines `bento-lfd calibrate
emg --timed` prints. `python -m daemon.app.simulate_all [--config F] [--seed N]
[--config-out FILE] [--follow-cues]` is the entry point `bento-lfd demo` starts in a process
of its own.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from daemon.config import Config, ConfigError, dump_toml, load
from daemon.devices.simulated import WireSimulators
from policy.files import write_atomic

log = logging.getLogger(__name__)

EMG_HOST = "127.0.0.1"
PROG = "bento-lfd simulate all"


def locations(sims: WireSimulators, real: Config) -> list[str]:
    """Where each device is served, one line each (what `simulate all` prints)."""
    a, e, g = real.arm, real.emg, real.glove

    def pty(path: str, pty_path: str | None) -> str:
        return path if pty_path in (None, path) else f"{path} -> {pty_path}"

    return [f"arm: {pty(a.port, sims.servo.pty_path)} (Dynamixel protocol {a.protocol}.0, "
            f"{a.baud} bit/s)",
            f"emg: {e.host} command {e.command_port} emg {e.emg_port} aux {e.aux_port} "
            f"(Trigno SDK, EMG {sims.trigno.emg_rate_hz:.3f} Hz)",
            f"glove: {pty(g.port, sims.glove.pty_path)} (CyberGlove, {g.sensors} sensors)"]


def _header(seed: int, base: Config) -> list[str]:
    return [f"Written by `{PROG}` (seed {seed}) from {base.source}: the real drivers",
            "pointed at its simulators. It is removed when they stop; the ports and ptys",
            "are valid only while they serve."]


def follow_cues(sims: WireSimulators, loop: asyncio.AbstractEventLoop) -> None:
    """The person hears each line read from stdin (in a thread: a blocking read must not hold
    up the loop); the reading ends at end of input or once the loop has closed."""

    def read() -> None:
        for line in sys.stdin:
            try:
                loop.call_soon_threadsafe(_hear, sims, line)
            except RuntimeError:  # the loop closed: the simulators have stopped
                return

    threading.Thread(target=read, name="simulate-all-cues", daemon=True).start()


def _hear(sims: WireSimulators, line: str) -> None:
    if sims.trigno is not None:
        task = sims.trigno.hear(line)
        if task is not None:
            log.info("the person heard the cue %r", task)


async def serve(cfg: Config, *, seed: int = 0, config_out: Path | None = None,
                link_dir: Path | None = None, emg_ports: str = "ephemeral",
                cues: bool = False) -> int:
    """Serve until SIGINT/SIGTERM (the person following stdin's cue lines if `cues`); the
    exit code."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):  # before anything starts: always a clean stop
        loop.add_signal_handler(sig, stop.set)
    ports = ((cfg.emg.command_port, cfg.emg.emg_port, cfg.emg.aux_port)
             if emg_ports == "config" else (0, 0, 0))
    links = (link_dir / "arm", link_dir / "glove") if link_dir is not None else (None, None)
    if config_out is not None:
        config_out.unlink(missing_ok=True)  # a caller waiting for it must not see a stale one
    sims = WireSimulators(cfg, seed, emg_host=EMG_HOST, emg_ports=ports,
                          arm_link=links[0], glove_link=links[1])
    try:
        real = await sims.start()
    except OSError as exc:
        print(f"{PROG}: cannot start the simulators: {exc}", file=sys.stderr)
        return 1
    if not real.emg.calibration:
        # The simulated person's EMG levels are emg.rest/emg.mvc's defaults, which a real
        # Trigno's are not: a daemon refuses an uncalibrated Trigno unless told so.
        real = dataclasses.replace(real, emg=dataclasses.replace(real.emg, uncalibrated=True))
    written = False
    try:
        if config_out is not None:
            try:
                write_atomic(config_out, dump_toml(real, _header(seed, cfg)))
            except OSError as exc:
                print(f"{PROG}: --config-out {config_out}: cannot write it ({exc})",
                      file=sys.stderr)
                return 2
            written = True
        if cues:
            follow_cues(sims, loop)
        for line in locations(sims, real):
            print(line, flush=True)
        if written:
            print(f"config: {config_out}", flush=True)
        log.info("simulated rig serving (seed %d); SIGINT or SIGTERM stops it", seed)
        await stop.wait()
    finally:
        if written and config_out is not None:
            with contextlib.suppress(OSError):
                config_out.unlink()
        await sims.stop()
    return 0


def main(cfg: Config, *, seed: int = 0, config_out: str | None = None,
         link_dir: str | None = None, emg_ports: str = "ephemeral",
         cues: bool = False) -> int:
    """`bento-lfd simulate all` with the parsed options; the exit code."""
    if seed < 0:
        print(f"{PROG}: --seed must be >= 0, got {seed}", file=sys.stderr)
        return 2
    if emg_ports not in ("ephemeral", "config"):
        print(f"{PROG}: --emg-ports must be 'ephemeral' or 'config', got {emg_ports!r}",
              file=sys.stderr)
        return 2
    links = None
    if link_dir is not None:
        links = Path(link_dir)
        try:
            links.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            print(f"{PROG}: --link-dir {link_dir}: {exc}", file=sys.stderr)
            return 2
    out = Path(config_out) if config_out is not None else None
    return asyncio.run(serve(cfg, seed=seed, config_out=out, link_dir=links,
                             emg_ports=emg_ports, cues=cues))


def entry(argv: Sequence[str] | None = None) -> int:
    """`python -m daemon.app.simulate_all`: what `bento-lfd demo` starts for each phase."""
    ap = argparse.ArgumentParser(prog="python -m daemon.app.simulate_all",
                                 description="The three wire-level simulators, as "
                                             "`bento-lfd simulate all` serves them.")
    ap.add_argument("--config", metavar="F", help="base configuration (default: defaults)")
    ap.add_argument("--seed", type=int, default=0, help="virtual person seed")
    ap.add_argument("--config-out", metavar="FILE",
                    help="write the configuration pointing the real drivers at them")
    ap.add_argument("--follow-cues", action="store_true",
                    help="the person follows the cue lines read from stdin (pipe in "
                         "`bento-lfd calibrate emg --timed`)")
    args = ap.parse_args(argv)
    try:
        cfg = load(args.config)
    except ConfigError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    return main(cfg, seed=args.seed, config_out=args.config_out, cues=args.follow_cues)


if __name__ == "__main__":
    sys.exit(entry())
