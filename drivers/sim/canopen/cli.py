"""`bento-lfd simulate arm` for a CANopen arm: `main(argv)` prints where it serves simulated
CiA 402 drives (`drivers.sim.canopen.simulator`) and serves until SIGINT/SIGTERM.

Run it as ``python -m drivers.sim.canopen.cli``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

import can

from drivers.canopen import protocol as co
from drivers.sim.canopen.simulator import DEFAULT_CHANNELS, CanDriveSimulator
from drivers.sim.canopen.spec import DriveSpec, default_spec
from drivers.sim.serving import stop_on_signals

__all__ = ["main"]


def _node_spec(text: str) -> DriveSpec:
    parts = text.split(":")
    if not 4 <= len(parts) <= 6:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected ID:POSITION:MIN:MAX[:MAX_VELOCITY[:ACCELERATION]]")
    try:
        values = [int(p, 0) for p in parts]
        return DriveSpec(*values)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: {exc}") from None


def _node_list(text: str) -> list[int]:
    try:
        nodes = [int(p, 0) for p in text.split(",") if p.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected node ids like 1,2,3") from None
    if not nodes or not all(1 <= n <= co.MAX_NODE for n in nodes):
        raise argparse.ArgumentTypeError(f"{text!r}: node ids are 1..127")
    return nodes


def main(argv: Sequence[str] | None = None) -> int:
    """`bento-lfd simulate arm` for a CANopen arm: serve drives until SIGINT/SIGTERM."""
    ap = argparse.ArgumentParser(
        prog="bento-lfd simulate arm",
        description="Simulated CiA 402 servo drives (CANopen) on a python-can bus.")
    ap.add_argument("--interface", default="virtual",
                    help="python-can interface: virtual (this process only), "
                         "udp_multicast (other processes; needs msgpack), socketcan")
    ap.add_argument("--channel", help="bus name / multicast group / CAN interface "
                    f"(default per interface: {DEFAULT_CHANNELS})")
    ap.add_argument("--bitrate", type=int, help="CAN bit rate, for interfaces that set it")
    ap.add_argument("--node", action="append", type=_node_spec, default=[],
                    metavar="ID:POSITION:MIN:MAX", help="a drive (repeatable); counts, and "
                    "optionally :MAX_VELOCITY[:ACCELERATION] in counts/s and counts/s²")
    ap.add_argument("--nodes", type=_node_list, default=None,
                    help="comma-separated node ids served with the default spec "
                         "(default 1,2,3,4,5 when no --node is given)")
    ap.add_argument("--physics-hz", type=float, default=250.0)
    ap.add_argument("--duration", type=float, help="serve this many seconds, then exit")
    args = ap.parse_args(argv)
    specs: list[DriveSpec] = list(args.node)
    nodes = args.nodes if args.nodes is not None else ([] if specs else [1, 2, 3, 4, 5])
    specs += [default_spec(n) for n in nodes if n not in {s.node for s in specs}]
    ids = [s.node for s in specs]
    if len(set(ids)) != len(ids):
        ap.error(f"node ids given twice: {ids}")
    if not args.physics_hz > 0:
        ap.error("--physics-hz must be positive")
    channel = args.channel or DEFAULT_CHANNELS.get(args.interface, "bento-can")
    sim = CanDriveSimulator(specs, interface=args.interface, channel=channel,
                            physics_hz=args.physics_hz, bitrate=args.bitrate)
    with stop_on_signals() as stop:
        try:
            try:
                sim.start()
            except (can.CanError, OSError, ValueError, ImportError) as exc:
                print(f"bento-lfd simulate arm: cannot open {args.interface} channel "
                      f"{channel}: {exc}", file=sys.stderr)
                return 1
            print(f"serving CiA 402 drives {','.join(map(str, sim.nodes))} on "
                  f"{args.interface} channel {channel}", flush=True)
            if args.interface == "virtual":
                print("note: a virtual bus reaches this process only", file=sys.stderr)
            deadline = None if args.duration is None else time.monotonic() + args.duration
            while not stop.wait(0.1):
                if deadline is not None and time.monotonic() >= deadline:
                    break
        finally:
            sim.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
