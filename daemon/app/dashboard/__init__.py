"""`bento-lfd dashboard`: a web page showing the running daemon live, in a process of its own.

It is a client of the daemon's status socket (`link`: one ``subscribe`` stream, the full
``status`` once a second, the pages' control requests), serves one page over HTTP and a
WebSocket (`server`, aiohttp), and checks who may use it (`security`: loopback by default, a
token elsewhere, same-origin and CSRF checks on control). The page (`static/`: HTML, CSS and
JavaScript whose charts are drawn on canvases by `charts.js`) needs no internet.
"""
