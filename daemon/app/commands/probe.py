"""`bento-lfd probe`: connect to the configured devices and report what answers (each
driver's probe in the registry, daemon.devices.registry)."""

from __future__ import annotations

import argparse
from typing import Any

from daemon.app.commands.common import EXIT_OK, add_config_arg, config, print_json

# What a probe reports as lists of per-unit findings, one line each (servos on a Dynamixel
# bus, nodes on a CANopen bus); every other key goes on one line after them.
_UNIT_KEYS = ("servos", "nodes")


def add_parser(subparsers: Any) -> None:
    s = subparsers.add_parser("probe", help="report what the configured devices answer")
    add_config_arg(s)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import asyncio

    from daemon.devices.registry import probe_report

    cfg = config(args)
    report = asyncio.run(probe_report(cfg))
    if args.json:
        print_json(report)
        return EXIT_OK
    for dev, info in report.items():
        print(f"{dev}: driver {info['driver']}" + (f" ({info['note']})" if "note" in info
                                                   else ""))
        for unit in [u for key in _UNIT_KEYS for u in info.get(key, [])]:
            print("  " + ", ".join(f"{k} {v}" for k, v in unit.items()))
        extra = {k: v for k, v in info.items() if k not in ("driver", "note", *_UNIT_KEYS)}
        if extra:
            print("  " + ", ".join(f"{k} {v}" for k, v in extra.items()))
    return EXIT_OK
