"""`bento-lfd dashboard`: a local web page showing the running daemon live (a client of its
status socket; `daemon.app.dashboard`)."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from daemon.app.commands.common import EXIT_OK, EXIT_RUNTIME, UsageError, add_config_arg, config


def add_parser(subparsers: Any) -> None:
    s = subparsers.add_parser("dashboard", help="a local web page: the daemon live (EMG, "
                              "joints, mode and faults, learning, timing, devices)")
    add_config_arg(s)
    s.add_argument("--listen", metavar="HOST:PORT", help="where to serve the page (default: "
                   "the configuration's dashboard.listen, 127.0.0.1:8787); an address other "
                   "than loopback needs a token")
    s.add_argument("--token", metavar="TOKEN", help="require this token on every request "
                   "(at least 16 characters; `auto`: a random one, printed); default: "
                   "$BENTO_LFD_DASHBOARD_TOKEN, else none on loopback")
    s.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    from daemon.app.dashboard.link import DaemonLink, Hub
    from daemon.app.dashboard.security import Guard, ListenError, choose_token, split_listen
    from daemon.app.dashboard.server import serve
    from daemon.core.startup import state_dir
    from daemon.core.status_server import resolve_socket_path

    cfg = config(args)
    try:
        host, port = split_listen(args.listen or cfg.dashboard.listen)
        token = choose_token(host, args.token, os.environ)
    except ListenError as exc:
        raise UsageError(f"dashboard: {exc}") from None
    path = resolve_socket_path(cfg.daemon.status_socket, state_dir(cfg))
    guard = Guard(host, port, token)

    def announce(url: str) -> None:
        print(f"dashboard: {url}", flush=True)
        print(f"dashboard: reading the daemon at {path} (Ctrl-C stops)", flush=True)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        link = DaemonLink(path, cfg.dashboard.rate_hz, Hub())
        await serve(link, guard, announce=announce, stop=stop)

    try:
        asyncio.run(main())
    except OSError as exc:  # the address is taken or cannot be bound
        print(f"bento-lfd dashboard: cannot listen on {host}:{port}: {exc.strerror or exc}",
              file=sys.stderr)
        return EXIT_RUNTIME
    return EXIT_OK
