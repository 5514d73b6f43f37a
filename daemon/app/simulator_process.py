"""The demo's simulated rig in a process of its own: `SimulatorProcess`.

``async with SimulatorProcess(cfg, seed) as (cfg_real, devices):`` starts `python -m
daemon.app.simulate_all` (the three wire-level simulators of `bento-lfd simulate all`, driven
by the virtual person of `seed`), waits for the configuration it writes, and yields it and the
real drivers built from it; leaving the block stops the process with SIGTERM (SIGKILL if it
does not stop in time), also on an error or Ctrl-C. So the simulators never share the
daemon's GIL, and this process imports no simulator code. With ``follow_cues=True``,
:meth:`SimulatorProcess.hear` passes a cue line to the simulated person through the
process's stdin (`--follow-cues`).
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import IO, Any

from daemon.config import Config, dump_toml, load
from daemon.devices.registry import Devices, build_devices

START_TIMEOUT_S = 60.0  # from the process's start to its configuration file
STOP_TIMEOUT_S = 10.0  # from SIGTERM to SIGKILL


class SimulatorProcessError(RuntimeError):
    """The simulators' process did not come up; the message holds the end of its stderr."""


class SimulatorProcess:
    """`python -m daemon.app.simulate_all` for one phase, and the real drivers pointed at it."""

    def __init__(self, cfg: Config, seed: int = 0, *, follow_cues: bool = False) -> None:
        self.cfg = cfg
        self.seed = seed
        self.follow_cues = follow_cues
        self.proc: subprocess.Popen[str] | None = None
        self.pid: int | None = None  # kept after the process has stopped
        self.returncode: int | None = None  # 0: it stopped cleanly on SIGTERM
        self._dir: tempfile.TemporaryDirectory[str] | None = None
        self._stderr: IO[str] | None = None

    async def __aenter__(self) -> tuple[Config, Devices]:
        try:
            real = await self._start()
            return real, build_devices(real, self.seed)
        except BaseException:
            self.stop()
            raise

    async def __aexit__(self, *exc: object) -> None:
        self.stop()

    def _command(self, base: Path, out: Path) -> list[str]:
        cmd = [sys.executable, "-m", "daemon.app.simulate_all", "--config", str(base),
               "--seed", str(self.seed), "--config-out", str(out)]
        return [*cmd, "--follow-cues"] if self.follow_cues else cmd

    async def _start(self) -> Config:
        """Start the process; the configuration it writes once all three simulators serve."""
        self._dir = tempfile.TemporaryDirectory(prefix="bento-lfd-sim-")
        d = Path(self._dir.name)
        base, out = d / "base.toml", d / "simulators.toml"
        base.write_text(dump_toml(self.cfg, ["The demo's configuration, for its simulators."]),
                        encoding="utf-8")
        self._stderr = (d / "stderr.log").open("w+", encoding="utf-8")
        self.proc = subprocess.Popen(
            self._command(base, out), stdin=subprocess.PIPE if self.follow_cues else
            subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self._stderr, text=True)
        self.pid = self.proc.pid
        end = time.monotonic() + START_TIMEOUT_S
        while not out.exists():
            if self.proc.poll() is not None:
                raise SimulatorProcessError(
                    f"the simulators' process exited {self.proc.returncode}: {self._tail()}")
            if time.monotonic() > end:
                raise SimulatorProcessError(f"the simulators did not start within "
                                            f"{START_TIMEOUT_S:g} s: {self._tail()}")
            await asyncio.sleep(0.05)
        return load(out)  # written atomically: complete once it exists

    def _tail(self, chars: int = 2000) -> str:
        if self._stderr is None:
            return ""
        self._stderr.flush()
        self._stderr.seek(0)
        return self._stderr.read()[-chars:].strip() or "(nothing on stderr)"

    def hear(self, text: str) -> None:
        """The simulated person hears `text` (a cue line), if it follows cues."""
        if self.proc is None or self.proc.stdin is None or self.proc.poll() is not None:
            return
        with contextlib.suppress(BrokenPipeError):
            self.proc.stdin.write(text.rstrip("\n") + "\n")
            self.proc.stdin.flush()

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after `STOP_TIMEOUT_S`; waits, so no process is left behind
        (synchronous, so that it also runs in a task being cancelled by Ctrl-C)."""
        proc, self.proc = self.proc, None
        if proc is not None:
            if proc.stdin is not None:
                with contextlib.suppress(OSError):
                    proc.stdin.close()
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            self.returncode = proc.returncode
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None
        if self._dir is not None:
            self._dir.cleanup()
            self._dir = None

    @property
    def info(self) -> dict[str, Any]:
        """What the demo's report says of it."""
        return {"pid": self.pid, "seed": self.seed, "follow_cues": self.follow_cues,
                "exit_code": self.returncode}
