"""The dashboard's web server (aiohttp): one page, its assets, a WebSocket, two control POSTs.

Routes: ``GET /`` the page (with its CSRF token), ``GET /static/NAME`` its script and style
(package data, held in memory: the page needs no internet), ``GET /ws`` the live messages
(`daemon.app.dashboard.link.Hub`: ``link``, ``status`` and ``frame``, each the newest only),
``GET /api/state`` the same as one JSON object, ``POST /api/mode`` (``{"mode": "learn"}``) and
``POST /api/clear_faults`` (``{}``), carried to the daemon's status socket, which answers them
as it answers ``bento-lfd status --mode``. Every request passes `_guard` (see
`daemon.app.dashboard.security`), and every response carries a strict Content-Security-Policy.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import socket
import struct
from importlib import resources
from typing import Any

from aiohttp import WSCloseCode, WSMsgType, web

from daemon.app.dashboard.link import DaemonLink, Hub
from daemon.app.dashboard.security import COOKIE, CSRF_HEADER, Guard
from daemon.app.status_client import StatusUnavailable

log = logging.getLogger("bento_lfd.dashboard")

ASSETS = {"app.js": "text/javascript", "charts.js": "text/javascript",
          "style.css": "text/css"}
MAX_PAGES = 16          # WebSocket clients at once
SEND_TIMEOUT_S = 5.0    # a page that takes no message for this long is disconnected
# The kernel's send buffer for a page: a few seconds of frames. Left to autotuning it grows
# to megabytes for a page that has stopped reading, which then never looks stalled.
PAGE_SNDBUF = 256 * 1024
PAGE_BUFFER = 128 * 1024  # unsent bytes beyond which a page skips messages
HEADERS = {
    "Content-Security-Policy": "default-src 'none'; script-src 'self'; style-src 'self'; "
                               "img-src 'self' data:; connect-src 'self'; base-uri 'none'; "
                               "form-action 'none'; frame-ancestors 'none'",
    "X-Frame-Options": "DENY", "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer", "Cache-Control": "no-store",
}
GUARD: web.AppKey[Guard] = web.AppKey("guard", Guard)
LINK: web.AppKey[DaemonLink] = web.AppKey("link", DaemonLink)
HUB: web.AppKey[Hub] = web.AppKey("hub", Hub)
PAGES: web.AppKey[dict[str, int]] = web.AppKey("pages", dict)
TEXTS: web.AppKey[dict[str, str]] = web.AppKey("texts", dict)  # the page and its assets
SOCKETS: web.AppKey[set[web.WebSocketResponse]] = web.AppKey("sockets", set)


def _asset(name: str) -> str:
    return resources.files("daemon.app.dashboard").joinpath("static", name).read_text("utf-8")


def _refuse(status: int, message: str) -> web.Response:
    return web.json_response({"ok": False, "error": message}, status=status, headers=HEADERS)


@web.middleware
async def _guard(request: web.Request, handler: Any) -> web.StreamResponse:
    g = request.app[GUARD]
    if not g.host_ok(request.headers.get("Host")):
        return _refuse(403, "unexpected Host header (the dashboard answers on its own "
                       "address only)")
    query_token = request.query.get("token")
    if not g.token_ok(request.cookies.get(COOKIE), request.headers.get("Authorization"),
                      query_token):
        return _refuse(401, "a valid token is needed: open the address `bento-lfd "
                       "dashboard` printed at start (…/?token=…)")
    control = request.method == "POST" or request.path == "/ws"
    if control and not g.same_origin(request.headers.get("Origin"), request.scheme,
                                     request.headers.get("Host")):
        return _refuse(403, "cross-origin request refused")
    if request.method == "POST" and not g.csrf_ok(request.headers.get(CSRF_HEADER)):
        return _refuse(403, "missing or invalid CSRF token: reload the page")
    if query_token is not None and g.token is not None and request.path == "/":
        # Keep the token in a cookie rather than in the address bar and the history.
        resp = web.Response(status=303, headers={**HEADERS, "Location": "/"})
        resp.set_cookie(COOKIE, g.token, httponly=True, samesite="Strict", path="/")
        return resp
    try:
        resp = await handler(request)
    except web.HTTPException as exc:
        exc.headers.update(HEADERS)
        raise
    if not isinstance(resp, web.WebSocketResponse):
        resp.headers.update(HEADERS)
    return resp


async def _page(request: web.Request) -> web.Response:
    html = request.app[TEXTS]["index.html"].replace("{{csrf}}", request.app[GUARD].new_csrf())
    return web.Response(text=html, content_type="text/html")


async def _static(request: web.Request) -> web.Response:
    name = request.match_info["name"]
    if name not in ASSETS:
        raise web.HTTPNotFound()
    return web.Response(text=request.app[TEXTS][name], content_type=ASSETS[name])


async def _state(request: web.Request) -> web.Response:
    hub = request.app[HUB]
    out = {kind: json.loads(text) for kind, _, text in hub.newest({})}
    return web.json_response(out)


async def _json_body(request: web.Request) -> dict[str, Any]:
    if request.content_type != "application/json":
        raise web.HTTPUnsupportedMediaType(text="send JSON (Content-Type: application/json)")
    try:
        body = await request.json()
    except ValueError:
        raise web.HTTPBadRequest(text="the body is not JSON") from None
    if not isinstance(body, dict):
        raise web.HTTPBadRequest(text="the body must be a JSON object")
    return body


async def _forward(request: web.Request, daemon_request: dict[str, Any]) -> web.Response:
    try:
        reply = await request.app[LINK].command(daemon_request)
    except StatusUnavailable as exc:
        return _refuse(503, f"the daemon did not answer: {exc}")
    log.info("page asked %s: %s", daemon_request, reply.get("result", reply.get("ok")))
    return web.json_response(reply, status=200 if reply.get("ok", True) else 409)


async def _mode(request: web.Request) -> web.Response:
    body = await _json_body(request)
    return await _forward(request, {"cmd": "mode", "mode": body.get("mode")})


async def _clear_faults(request: web.Request) -> web.Response:
    await _json_body(request)
    return await _forward(request, {"cmd": "clear_faults"})


async def _ws(request: web.Request) -> web.StreamResponse:
    pages, sockets = request.app[PAGES], request.app[SOCKETS]
    if len(sockets) >= MAX_PAGES:
        return _refuse(503, f"too many pages open (limit {MAX_PAGES})")
    ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=4096)
    await ws.prepare(request)
    sock = request.transport.get_extra_info("socket") if request.transport else None
    if sock is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, PAGE_SNDBUF)
    sockets.add(ws)
    pages["opened"] += 1
    request.app[HUB].readers += 1
    sender = asyncio.create_task(_send_loop(request, ws), name="dashboard-page")
    try:
        async for msg in ws:  # the page sends nothing: control goes through the POSTs
            if msg.type == WSMsgType.ERROR:
                break
    finally:
        sockets.discard(ws)
        request.app[HUB].readers -= 1
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await sender
        t = request.transport
        if t is not None and t.get_write_buffer_size():
            # Closed (e.g. by the heartbeat) with bytes the page never took: a graceful close
            # would wait for them for ever.
            _cut(t)
    return ws


def _cut(t: asyncio.BaseTransport) -> None:
    """Drop a page's connection at once: a reset, discarding what it never took (a plain
    close would keep the kernel sending it for minutes)."""
    sock = t.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    t.abort()


async def _send_loop(request: web.Request, ws: web.WebSocketResponse) -> None:
    """The newest of each kind, as soon as there is one. A page slower than the stream skips
    what it has missed; one that leaves more than PAGE_BUFFER unsent skips everything, and after
    SEND_TIMEOUT_S of that is cut off (nothing is buffered for it beyond that)."""
    hub, pages = request.app[HUB], request.app[PAGES]
    loop = asyncio.get_running_loop()
    seen: dict[str, int] = {}
    taken = loop.time()  # when the page last took a message
    while not ws.closed:
        news = await hub.wait(seen)
        t = request.transport
        if t is None:
            return
        backlog = t.get_write_buffer_size() > PAGE_BUFFER
        if backlog and loop.time() - taken > SEND_TIMEOUT_S:
            pages["stalled"] += 1
            log.warning("a page took no message for %.0f s: disconnected", SEND_TIMEOUT_S)
            _cut(t)
            return
        for kind, version, text in news:
            if kind == "frame":
                pages["skipped"] += version - seen.get(kind, version - 1) - 1 + backlog
            seen[kind] = version
            if backlog:
                continue
            try:
                await asyncio.wait_for(ws.send_str(text), SEND_TIMEOUT_S)
            except (TimeoutError, ConnectionError):
                _cut(t)
                return
        if not backlog:
            taken = loop.time()


async def _close_pages(app: web.Application) -> None:
    """At shutdown: tell every page (it reconnects to the next dashboard) instead of waiting
    for it to leave."""
    for ws in list(app[SOCKETS]):
        with contextlib.suppress(Exception):
            await asyncio.wait_for(ws.close(code=WSCloseCode.GOING_AWAY,
                                            message=b"dashboard stopping"), 1.0)


def build_app(link: DaemonLink, guard: Guard) -> web.Application:
    app = web.Application(middlewares=[_guard], client_max_size=4096)
    app[GUARD], app[LINK], app[HUB] = guard, link, link.hub
    app[PAGES] = {"opened": 0, "skipped": 0, "stalled": 0}
    app[SOCKETS] = set()
    app.on_shutdown.append(_close_pages)
    app[TEXTS] = {name: _asset(name) for name in (*ASSETS, "index.html")}
    app.router.add_get("/", _page)
    app.router.add_get("/static/{name}", _static)
    app.router.add_get("/ws", _ws)
    app.router.add_get("/api/state", _state)
    app.router.add_post("/api/mode", _mode)
    app.router.add_post("/api/clear_faults", _clear_faults)
    return app


async def serve(link: DaemonLink, guard: Guard, *, announce: Any = print,
                stop: asyncio.Event | None = None) -> None:
    """Serve until `stop` is set (or the task is cancelled); `announce(url)` once listening
    (the bound port replaces a port 0)."""
    runner = web.AppRunner(build_app(link, guard), access_log=None, handle_signals=False,
                           shutdown_timeout=2.0)
    await runner.setup()
    try:
        site = web.TCPSite(runner, guard.host, guard.port, reuse_address=True)
        await site.start()
        guard.port = int(runner.addresses[0][1])
        host = f"[{guard.host}]" if ":" in guard.host else guard.host
        announce(f"http://{host}:{guard.port}/"
                 + (f"?token={guard.token}" if guard.token else ""))
        linking = asyncio.create_task(link.run(), name="dashboard-link")
        try:
            await (stop.wait() if stop is not None else asyncio.Future())
        finally:
            linking.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await linking
    finally:
        await runner.cleanup()
