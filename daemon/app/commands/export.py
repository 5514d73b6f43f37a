"""`bento-lfd export RECORDING --out FILE.csv`: the tick-rate demonstration table of a
recording."""

from __future__ import annotations

import argparse
from typing import Any

from daemon.app.commands.common import EXIT_OK, UsageError, add_config_arg, config


def add_parser(subparsers: Any) -> None:
    s = subparsers.add_parser("export", help="tick-rate demonstration table of a recording")
    s.add_argument("recording", metavar="RECORDING")
    s.add_argument("--out", metavar="FILE.csv", required=True)
    add_config_arg(s)
    s.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from daemon.recording.export import demonstration_checks, export_csv
    from daemon.recording.format import RecordingError

    cfg = config(args)
    try:
        joints = list(cfg.policy.joints)
        limits, bounds = demonstration_checks(cfg, joints)
        report = export_csv(args.recording, args.out, joints, tick_s=cfg.daemon.tick_s,
                            limits=limits, velocity_bounds=bounds)
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {args.out}" + (f" ({report})" if report else ""))
    return EXIT_OK
