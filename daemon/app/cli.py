"""`bento-lfd`: the one console script (DESIGN "Contracts", CLI).

Exit codes: 0 ok; 2 usage or configuration error (the message names the key or file);
1 runtime failure; 141 when the reader of stdout went away (``| head``: quiet, as for Unix
tools killed by SIGPIPE). Bad input never produces a traceback; set BENTO_LFD_DEBUG=1 to see
one for an internal error.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import select
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from daemon.config import Config, ConfigError, load

log = logging.getLogger("bento_lfd")

EXIT_OK, EXIT_RUNTIME, EXIT_USAGE = 0, 1, 2


class UsageError(Exception):
    """Bad arguments or input files: exit 2 with the message."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        raise UsageError(f"{self.prog}: {message}")


# ---------------------------------------------------------------------------------------------
# helpers

def _config(args: argparse.Namespace) -> Config:
    return load(getattr(args, "config", None))


class Progress:
    """A one-line progress bar on stderr, only when stderr is a terminal and not --json."""

    def __init__(self, label: str, enabled: bool) -> None:
        self.label = label
        self.enabled = enabled and sys.stderr.isatty()
        self.t0 = time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        frac = done / total if total else 1.0
        bar = "#" * int(frac * 30)
        sys.stderr.write(f"\r{self.label} [{bar:<30}] {frac * 100:5.1f}% "
                         f"{time.perf_counter() - self.t0:6.1f} s")
        if done >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _read_demo(path: str, cfg: Config) -> Any:
    from daemon.recording.export import demonstration_checks
    from policy.demonstration import DemonstrationError, read_csv

    p = Path(path)
    joints = list(cfg.policy.joints)
    limits, bounds = demonstration_checks(cfg, joints)
    if p.is_dir():
        from daemon.recording.export import demonstration_from_recording
        from daemon.recording.recorder import RecordingError

        try:
            demo, report = demonstration_from_recording(p, joints, tick_s=cfg.daemon.tick_s,
                                                        limits=limits, velocity_bounds=bounds)
        except RecordingError as exc:
            raise UsageError(str(exc)) from None
        log.info("%s: %s", p, report)
        return demo
    try:
        return read_csv(p, joints=joints, limits=limits, tick_s=cfg.daemon.tick_s,
                        velocity_bounds=bounds)
    except DemonstrationError as exc:
        raise UsageError(str(exc)) from None


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, allow_nan=False))


# ---------------------------------------------------------------------------------------------
# train / evaluate / simulate demonstration

def cmd_train(args: argparse.Namespace) -> int:
    from daemon.core import learners
    from policy.training import Replay, train, warm_up

    cfg = _config(args)
    minutes = cfg.training.minutes if args.minutes is None else args.minutes
    if not (math.isfinite(minutes) and minutes > 0):
        raise UsageError(f"--minutes must be > 0, got {minutes}")
    seed = cfg.training.seed if args.seed is None else args.seed
    if seed < 0:
        raise UsageError(f"--seed must be >= 0, got {seed}")
    demo = _read_demo(args.demo, cfg)
    setup = learners.setup_from_config(cfg)
    warm_up()
    bank = setup.new_bank()
    replay = Replay(demo, setup.joints, setup.space, setup.coder, setup.params, bank,
                    setup.tick_s, setup.hold_s, setup.bounds, seed=seed)
    progress = Progress("training", not args.json)
    result = train(replay, minutes, cfg.training.window_s, progress=progress)
    curve = [{"window_end_s": round((w + 1) * result.window_s, 6),
              "mae": {j: float(result.curve[w, k, 0]) for k, j in enumerate(setup.joints)}}
             for w in range(result.curve.shape[0])]
    summary = {"ticks": result.ticks, "seconds": result.seconds,
               "wall_s": result.wall_s, "realtime_factor": result.realtime_factor,
               "seed": seed, "minutes": minutes, "demonstration": str(args.demo),
               "demonstration_rows": len(demo.t), "curve": curve}
    try:
        learners.save(args.out, setup, bank, summary)
    except ValueError as exc:  # a diverged learner is refused rather than saved
        log.error("%s: weights not saved: %s", args.out, exc)
        return EXIT_RUNTIME
    if args.json:
        _print_json({**summary, "weights": str(args.out)})
    else:
        first, last = curve[0]["mae"], curve[-1]["mae"]
        print(f"trained {minutes:g} min of experience ({result.ticks} ticks) in "
              f"{result.wall_s:.2f} s: {result.realtime_factor:,.0f}x real time")
        print(f"{'joint':<12} {'first window':>14} {'last window':>13}   (mean |error|, rad)")
        for j in setup.joints:
            print(f"{j:<12} {first[j]:>14.4f} {last[j]:>13.4f}")
        print(f"weights written to {args.out}")
    return EXIT_OK


def cmd_evaluate(args: argparse.Namespace) -> int:
    from daemon.core import learners
    from policy.evaluation import evaluate
    from policy.training import warm_up
    from policy.weights import WeightsError

    cfg = _config(args)
    demo = _read_demo(args.demo, cfg)
    setup = learners.setup_from_config(cfg)
    try:
        bank, _meta = learners.load(args.weights, setup)
    except WeightsError as exc:
        raise UsageError(str(exc)) from None
    warm_up()
    ev = evaluate(demo, setup.joints, bank, setup.coder, setup.params, setup.space,
                  setup.bounds, setup.tick_s, setup.hold_s, cfg.training.window_s,
                  seed=cfg.training.seed)
    if args.plot:
        from daemon.app.plots import PlotUnavailable, plot_trajectories

        try:
            plot_trajectories(ev, args.plot)
        except PlotUnavailable as exc:
            raise UsageError(str(exc)) from None
    if args.json:
        _print_json(ev.as_json())
    else:
        print(f"{'joint':<12} {'ACRL sampled':>13} {'ACRL greedy':>12} {'reactive':>9}"
              "   (mean |error|, rad)")
        for j, e in ev.summary().items():
            print(f"{j:<12} {e.acrl_mae:>13.4f} {e.acrl_greedy_mae:>12.4f} "
                  f"{e.reactive_mae:>9.4f}")
        print(f"\nper {ev.window_s / 60:g}-minute window, greedy policy: median [q1, q3] of "
              "|error|, rad")
        print(f"{'window':<8}" + "".join(f"{j:>24}" for j in ev.joints))
        for w in range(ev.windows.shape[0]):
            cells = "".join(f"{ev.windows[w, k, 1, 2]:>10.4f} [{ev.windows[w, k, 1, 1]:.3f}, "
                            f"{ev.windows[w, k, 1, 3]:.3f}]" for k in range(len(ev.joints)))
            print(f"{w + 1:<8}{cells}")
        if args.plot:
            print(f"trajectories plotted to {args.plot}")
    return EXIT_OK


def cmd_simulate(args: argparse.Namespace) -> int:
    if args.what in ("arm", "emg", "glove"):
        from daemon.devices import registry

        request = registry.SimulateRequest(seed=args.seed, link=args.link)
        try:
            return registry.simulate(args.what, _config(args), request)
        except registry.DeviceConfigError as exc:
            raise UsageError(str(exc)) from None
    if args.what == "all":
        from daemon.app import simulate_all
        return simulate_all.main(_config(args), seed=args.seed, config_out=args.config_out,
                                 link_dir=args.link_dir, emg_ports=args.emg_ports)
    if args.what != "demonstration":
        return _not_built(f"simulate {args.what}")
    from daemon.app.synthetic import generate_demonstration
    from policy.demonstration import write_csv

    if args.out is None:
        raise UsageError("simulate demonstration: --out FILE.csv is required")
    if not (math.isfinite(args.seconds) and args.seconds > 0):
        raise UsageError(f"--seconds must be > 0, got {args.seconds}")
    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    cfg = _config(args)
    try:
        demo = generate_demonstration(cfg, args.seconds, args.seed)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    write_csv(demo, args.out)
    print(f"wrote {len(demo.t)} rows ({args.seconds:g} s, seed {args.seed}) to {args.out}")
    return EXIT_OK


# ---------------------------------------------------------------------------------------------
# run / status / export

def _devices(cfg: Config, seed: int = 0) -> Any:
    from daemon.devices.registry import DeviceConfigError, build_devices

    try:
        return build_devices(cfg, seed)
    except DeviceConfigError as exc:
        raise UsageError(str(exc)) from None


def cmd_run(args: argparse.Namespace) -> int:
    import asyncio

    from daemon.core.controller import Mode
    from daemon.core.runtime import Daemon, RunOptions, StartupError

    cfg = _config(args)
    # The daemon logs from a writer thread: a stalled journal must never stall the ticks.
    log_writer = _setup_logging(args.log_level or cfg.daemon.log_level, background=True)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"--duration must be > 0 seconds, got {args.duration}")
    options = RunOptions(mode=Mode(args.mode), duration_s=args.duration,
                         record_dir=Path(args.record) if args.record else None,
                         weights=Path(args.weights) if args.weights else None,
                         config_path=Path(args.config) if args.config else None)
    devices = _devices(cfg, seed=0)
    try:
        daemon = Daemon(cfg, devices, options)  # refuses e.g. a Trigno with no calibration
        summary = _run_loop(cfg, daemon.run, asyncio)
    except StartupError as exc:
        raise UsageError(str(exc)) from None
    finally:
        log_writer.flush(1.0)
    if args.json:
        _print_json(summary.as_dict())
    else:
        t = summary.as_dict()
        lat = t["lateness_ms"]
        print(f"{t['ticks']} ticks in mode {t['mode']}; lateness p50 {lat.get('p50')} ms, "
              f"p99 {lat.get('p99')} ms, max {lat.get('max')} ms; overruns {t['overruns']}; "
              f"faults {len(t['faults'])}")
    return summary.exit_code


def _run_loop(cfg: Config, main: Callable[[], Any], asyncio: Any) -> Any:
    """Run on uvloop when configured and installed, else on the standard loop."""
    factory = None
    if cfg.daemon.event_loop == "uvloop":
        try:
            import uvloop

            factory = uvloop.new_event_loop
        except ImportError:
            log.warning("daemon.event_loop = \"uvloop\" but uvloop is not installed; "
                        "using the standard event loop")
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(main())


class _Version(argparse.Action):
    def __call__(self, parser: argparse.ArgumentParser, *_: Any) -> None:
        from daemon import version_string

        print(f"bento-lfd {version_string()}")
        parser.exit()


def _watch_status(path: Path) -> int:
    """`status --watch`: redraw in place once a second; a daemon that goes away is shown as
    such and watched for until Ctrl-C."""
    import asyncio

    from daemon.app.status_view import format_status
    from daemon.core.status_server import StatusUnavailable, query

    out = sys.stdout
    out.write("\x1b[H\x1b[2J")
    try:
        while True:
            started = time.monotonic()
            try:
                text = format_status(asyncio.run(query(path, {"cmd": "status"})))
            except StatusUnavailable as exc:
                text = f"mode: -\n{exc}\n(watching; Ctrl-C to stop)"
            stamp = time.strftime("%H:%M:%S")
            out.write(f"\x1b[H{text}\n\nupdated {stamp}; Ctrl-C to stop\x1b[J")
            out.flush()
            time.sleep(max(0.0, 1.0 - (time.monotonic() - started)))
    except KeyboardInterrupt:
        out.write("\n")
        return EXIT_OK


def cmd_status(args: argparse.Namespace) -> int:
    import asyncio

    from daemon.app.status_view import format_reply, format_status
    from daemon.core.runtime import state_dir
    from daemon.core.status_server import StatusUnavailable, query, resolve_socket_path

    cfg = _config(args)
    path = resolve_socket_path(cfg.daemon.status_socket, state_dir(cfg))
    if args.watch:
        if args.json or args.mode or args.clear_faults:
            raise UsageError("status --watch shows the status only (not with --json, --mode "
                             "or --clear-faults)")
        if not sys.stdout.isatty():
            raise UsageError("status --watch needs a terminal; programs use status --json")
        return _watch_status(path)
    request: dict[str, Any] = {"cmd": "status"}
    if args.mode:
        request = {"cmd": "mode", "mode": args.mode}
    elif args.clear_faults:
        request = {"cmd": "clear_faults"}
    try:
        reply = asyncio.run(query(path, request))
    except StatusUnavailable as exc:
        print(f"bento-lfd status: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    if args.json:
        _print_json(reply)
    elif request["cmd"] == "status":
        print(format_status(reply))
    else:
        print(format_reply(request["cmd"], reply))
    return EXIT_OK if reply.get("ok", True) else EXIT_RUNTIME


def cmd_export(args: argparse.Namespace) -> int:
    from daemon.recording.export import demonstration_checks, export_csv
    from daemon.recording.recorder import RecordingError

    cfg = _config(args)
    try:
        joints = list(cfg.policy.joints)
        limits, bounds = demonstration_checks(cfg, joints)
        report = export_csv(args.recording, args.out, joints, tick_s=cfg.daemon.tick_s,
                            limits=limits, velocity_bounds=bounds)
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {args.out}" + (f" ({report})" if report else ""))
    return EXIT_OK


def cmd_demo(args: argparse.Namespace) -> int:
    from daemon.app.demo import run_demo

    cfg = _config(args)
    for name in ("record_s", "deploy_s"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v >= 5.0):
            raise UsageError(f"--{name.replace('_', '-')} must be at least 5 seconds, got {v}")
    minutes = cfg.training.minutes if args.minutes is None else args.minutes
    if not (math.isfinite(minutes) and minutes > 0):
        raise UsageError(f"--minutes must be > 0, got {minutes}")
    logging.getLogger().setLevel((args.log_level or "warning").upper())
    from daemon.devices.simulated import SimulatedRig

    result = run_demo(cfg, Path(args.out), SimulatedRig,
                      record_s=args.record_s, deploy_s=args.deploy_s, minutes=minutes,
                      seed=args.seed, progress=not args.json)
    if args.json:
        _print_json(result.as_json())
    else:
        print(f"{'joint':<12} {'deployed policy':>16} {'reactive baseline':>18}"
              "   (mean |error|, rad)")
        for j in result.joints:
            print(f"{j:<12} {result.deployed_mae[j]:>16.4f} {result.reactive_mae[j]:>18.4f}")
        print(f"report, plots, recordings and weights in {args.out}/")
    return EXIT_OK


def cmd_probe(args: argparse.Namespace) -> int:
    import asyncio

    from daemon.devices.registry import probe_report

    cfg = _config(args)
    report = asyncio.run(probe_report(cfg))
    if args.json:
        _print_json(report)
        return EXIT_OK
    for dev, info in report.items():
        print(f"{dev}: driver {info['driver']}" + (f" ({info['note']})" if "note" in info
                                                   else ""))
        for s in info.get("servos", []) + info.get("nodes", []):
            print("  " + ", ".join(f"{k} {v}" for k, v in s.items()))
        extra = {k: v for k, v in info.items()
                 if k not in ("driver", "note", "servos", "nodes")}
        if extra:
            print("  " + ", ".join(f"{k} {v}" for k, v in extra.items()))
    return EXIT_OK


def _calibrate_emg(cfg: Config, args: argparse.Namespace) -> int:
    import asyncio

    from daemon.app.calibrate_emg import (
        HOLD_S,
        PREPARE_S,
        check_timing,
        levels_table,
        run_calibration,
    )
    from drivers.base import DeviceError
    from policy.emg_calibration import CalibrationError, save_calibration

    if not args.out:
        raise UsageError("calibrate emg: --out FILE.json is required")
    if cfg.emg.driver != "trigno":
        raise UsageError(f"calibrate emg: [emg] driver is {cfg.emg.driver!r}: the simulated "
                         "EMG needs no calibration (its levels are emg.rest and emg.mvc); set "
                         "driver = \"trigno\" to calibrate a Trigno (or its simulator)")
    hold = HOLD_S if args.hold is None else args.hold
    prepare = PREPARE_S if args.prepare is None else args.prepare
    problem = check_timing(hold, prepare)
    if problem:
        raise UsageError(f"calibrate emg: {problem}")
    emg = _devices(cfg).emg

    def say(text: str) -> None:
        print(text, flush=True)  # flushed: a program may follow the cues through a pipe

    try:
        norm, how = asyncio.run(run_calibration(emg, cfg, timed=args.timed, say=say,
                                                hold_s=hold, prepare_s=prepare))
    except (CalibrationError, DeviceError) as exc:
        print(f"bento-lfd calibrate emg: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    try:
        save_calibration(args.out, norm, tau=cfg.emg.tau, how=how)
    except OSError as exc:
        print(f"bento-lfd calibrate emg: --out {args.out}: cannot write it ({exc})",
              file=sys.stderr)
        return EXIT_RUNTIME
    for line in levels_table(norm, cfg):
        print(line)
    print(f"EMG calibration written to {args.out}; set [emg] calibration = \"{args.out}\"")
    return EXIT_OK


def cmd_calibrate(args: argparse.Namespace) -> int:
    import asyncio

    cfg = _config(args)
    if args.what == "emg":
        return _calibrate_emg(cfg, args)
    if args.timed:
        raise UsageError("calibrate glove: --timed is for calibrate emg")
    if cfg.glove.driver != "cyberglove":
        raise UsageError("calibrate glove: set [glove] driver = \"cyberglove\" and its port "
                         "(a simulated glove needs no calibration)")
    if not args.out:
        raise UsageError("calibrate glove: --out FILE.json is required")
    from drivers.cyberglove.calibration import DEFAULT_POSES, calibrate

    glove = _devices(cfg).glove

    async def prompt(text: str) -> None:
        await asyncio.to_thread(input, f"{text}  [Enter when ready] ")

    async def run() -> Any:
        await glove.connect()
        try:
            return await calibrate(glove, DEFAULT_POSES, prompt)
        finally:
            await glove.close()

    cal = asyncio.run(run())
    cal.save(args.out)
    print(f"glove calibration written to {args.out}; set [glove] calibration = \"{args.out}\"")
    return EXIT_OK


# ---------------------------------------------------------------------------------------------
# not built yet

def _not_built(what: str) -> int:
    print(f"bento-lfd {what}: not built yet in this version of bento-lfd", file=sys.stderr)
    return EXIT_USAGE


def _stub(name: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        if getattr(args, "config", None):
            _config(args)  # a bad configuration is still reported as such
        return _not_built(name)

    return run


# ---------------------------------------------------------------------------------------------
# parser

def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="bento-lfd", description="Teach a myoelectric prosthesis by demonstration "
                "with the intact arm (actor-critic reinforcement learning).")
    p.add_argument("--log-level", default=None, choices=["debug", "info", "warning", "error"],
                   help="logging threshold (default: the configuration's daemon.log_level)")
    p.add_argument("--version", action=_Version, nargs=0,
                   help="print the version (and the git commit when run from a checkout)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    def cfg_arg(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--config", metavar="F", help="configuration file laid over the "
                        "embedded defaults (simulated devices)")

    s = sub.add_parser("demo", help="all three phases on simulated hardware")
    s.add_argument("--out", metavar="DIR", default="bento-lfd-demo")
    s.add_argument("--json", action="store_true")
    cfg_arg(s)
    s.add_argument("--record-s", type=float, default=120.0,
                   help="seconds of demonstration to record in Phase I (default 120)")
    s.add_argument("--deploy-s", type=float, default=60.0,
                   help="seconds of deployment in Phase III (default 60)")
    s.add_argument("--minutes", type=float, default=None,
                   help="minutes of training experience (default: training.minutes, 45)")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=cmd_demo)

    s = sub.add_parser("run", help="the daemon (what systemd runs)")
    cfg_arg(s)
    s.add_argument("--mode", choices=["record", "learn", "deploy"], default="deploy")
    s.add_argument("--duration", type=float, metavar="S")
    s.add_argument("--record", metavar="DIR")
    s.add_argument("--weights", metavar="F")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_run)

    s = sub.add_parser("train", help="Phase II: learn from a demonstration")
    s.add_argument("demo", metavar="DEMO", help="demonstration CSV")
    s.add_argument("--out", metavar="WEIGHTS", required=True)
    cfg_arg(s)
    s.add_argument("--minutes", type=float, default=None,
                   help="minutes of experience (default: training.minutes, 45)")
    s.add_argument("--seed", type=int, default=None)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_train)

    s = sub.add_parser("evaluate", help="replay a held-out demonstration with learned weights")
    s.add_argument("demo", metavar="DEMO", help="demonstration CSV")
    s.add_argument("--weights", metavar="WEIGHTS", required=True)
    cfg_arg(s)
    s.add_argument("--json", action="store_true")
    s.add_argument("--plot", metavar="FILE", help="write a PNG of target and achieved angles")
    s.set_defaults(func=cmd_evaluate)

    s = sub.add_parser("export", help="tick-rate demonstration table of a recording")
    s.add_argument("recording", metavar="RECORDING")
    s.add_argument("--out", metavar="FILE.csv", required=True)
    cfg_arg(s)
    s.set_defaults(func=cmd_export)

    s = sub.add_parser("probe", help="report what the configured devices answer")
    cfg_arg(s)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_probe)

    s = sub.add_parser("simulate", help="serve simulated devices, or write a demonstration")
    s.add_argument("what", choices=["arm", "emg", "glove", "all", "demonstration"])
    cfg_arg(s)
    s.add_argument("--out", metavar="FILE.csv")
    s.add_argument("--seconds", type=float, default=300.0)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--link", metavar="PATH", help="arm: also serve the pty under this path "
                   "(a symlink that survives a simulated unplug)")
    s.add_argument("--config-out", metavar="FILE", help="all: write the configuration that "
                   "points `bento-lfd run` at the simulators, once they are all up (removed "
                   "when they stop)")
    s.add_argument("--link-dir", metavar="DIR", help="all: also serve the ptys as DIR/arm and "
                   "DIR/glove")
    s.add_argument("--emg-ports", choices=["ephemeral", "config"], default="ephemeral",
                   help="all: the Trigno server listens on ephemeral ports (default; the "
                   "SDK's fixed 50040/50043/50044 are often taken) or on the configuration's "
                   "[emg] ports; --config-out carries the real ports either way")
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("calibrate", help="guided EMG or glove calibration")
    s.add_argument("what", choices=["emg", "glove"])
    cfg_arg(s)
    s.add_argument("--out", metavar="FILE", help="where to write the calibration file")
    s.add_argument("--timed", action="store_true", help="emg: no Enter; each cue is printed "
                   "and its recording starts --prepare seconds later (scripts, tests)")
    s.add_argument("--hold", type=float, metavar="S",
                   help="emg: seconds of each recording (rest, each contraction; default 5)")
    s.add_argument("--prepare", type=float, metavar="S",
                   help="emg --timed: seconds from a cue to its recording (default 3)")
    s.set_defaults(func=cmd_calibrate)

    s = sub.add_parser("status", help="ask the running daemon")
    s.add_argument("--json", action="store_true")
    s.add_argument("--watch", action="store_true",
                   help="redraw the status once a second on the terminal, until Ctrl-C")
    cfg_arg(s)
    g = s.add_mutually_exclusive_group()
    g.add_argument("--mode", choices=["record", "learn", "deploy"],
                   help="switch the running daemon's mode (stop, switch, resume)")
    g.add_argument("--clear-faults", action="store_true",
                   help="clear latched faults whose condition has gone")
    s.set_defaults(func=cmd_status)
    return p


def _setup_logging(level: str, background: bool = False) -> Any:
    from daemon.core import logs
    return logs.setup(level, background=background)


# A reader that closed stdout early (`bento-lfd evaluate | head`) ends the command quietly
# with the status a shell shows for a Unix tool killed by SIGPIPE (128 + 13): not 0, since
# the output was cut short, and not 1, since nothing failed (a pipeline's status is the last
# command's unless `set -o pipefail`, which then flags the cut as it would for `cat`).
EXIT_PIPE = 141


def _stdout_reader_gone() -> bool:
    """Whether stdout is a pipe (or socket) whose reading end is closed: poll reports an
    error on it. A BrokenPipeError from anything else (a device, a socket) is a real error."""
    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poller.poll(0))
    except (AttributeError, OSError, ValueError):  # no stdout, or not a file descriptor
        return False


def _internal_error(exc: BaseException) -> int:
    print(f"bento-lfd: internal error: {type(exc).__name__}: {exc} "
          "(set BENTO_LFD_DEBUG=1 for a traceback)", file=sys.stderr)
    return EXIT_RUNTIME


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        _setup_logging(args.log_level or "info")
        return int(args.func(args))
    except (UsageError, ConfigError) as exc:
        print(f"bento-lfd: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        raise  # main() tells a closed stdout from a real error
    except Exception as exc:  # an internal error: one clear line, not a traceback
        if os.environ.get("BENTO_LFD_DEBUG"):
            raise
        return _internal_error(exc)


def main(argv: Sequence[str] | None = None) -> int:
    try:
        try:
            return _main(argv)
        finally:
            if sys.stdout is not None:
                sys.stdout.flush()  # a closed pipe shows here, not as "Exception ignored"
    except BrokenPipeError as exc:
        if not _stdout_reader_gone():
            if os.environ.get("BENTO_LFD_DEBUG"):
                raise
            return _internal_error(exc)
        # The Python docs' recipe: point stdout at devnull so that the interpreter's own
        # flush at exit cannot fail again, and leave without a word.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return EXIT_PIPE
    except OSError as exc:  # only flushing stdout gets here, e.g. a full disk behind `>`
        if os.environ.get("BENTO_LFD_DEBUG"):
            raise
        return _internal_error(exc)


if __name__ == "__main__":
    sys.exit(main())
