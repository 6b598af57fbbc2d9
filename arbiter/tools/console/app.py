"""The console's web application: Starlette (ASGI routing, static files, WebSockets) served by
uvicorn in a thread of its own.

Why this stack: both are small, widely used and maintained (encode/starlette, encode/uvicorn),
pure Python wheels on PyPI, and give WebSockets without a framework around them; the page is
static files shipped in the package (``static/``, the vendored uPlot included), so nothing is
fetched from a CDN. Routes: ``/`` the page, ``/static/...`` its files, ``/ws`` the one WebSocket
of a page, ``/status`` the console's counters as JSON (for scripts and the tests).

A WebSocket whose ``Origin`` is not this console's own address is refused before it is accepted
(HTTP 403) and counted (``foreign-origin``): a page of another site, open in the same browser,
must not fly the vehicle.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

from starlette.applications import Starlette
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect


STATIC = Path(__file__).parent / "static"


def allowed_origins(host: str, port: int) -> set[str]:
    """The origins of this console's own page: the address it serves, and loopback's two names."""
    hosts = {host, "127.0.0.1", "localhost"} if host in ("127.0.0.1", "localhost", "::1") else {host}
    return {f"http://{h}:{port}" for h in hosts} | ({f"http://[::1]:{port}"} if host == "::1" else set())


def build_app(console, origins: set[str]) -> Starlette:
    """``console``: a :class:`.bridge.Console` (live) or a :class:`.playback.Playback`."""
    async def index(request):
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def status(request):
        return JSONResponse(console.status())

    async def socket(ws: WebSocket):
        if ws.headers.get("origin") not in origins:
            console.refuse("foreign-origin")
            await ws.close(code=1008)  # before accept: the handshake is answered 403
            return
        vehicle = ws.query_params.get("vehicle")
        if vehicle is not None and vehicle not in console.lanes:
            console.refuse("unknown-vehicle")
            await ws.close(code=1008)
            return
        console.loop = asyncio.get_running_loop()
        await ws.accept()
        while not console.vehicles:  # discovery (bridge.Console): none yet; the page waits for the first
            await asyncio.sleep(0.1)
        vehicle = console.vehicles[0] if vehicle is None else vehicle
        page = console.join(ws, vehicle, await _other_operator(vehicle))
        sender = asyncio.create_task(_send(page))
        try:
            while True:
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    if msg.get("code") == 1009:  # a frame over ws_max_size: uvicorn closed the socket
                        console.refuse("oversize")
                    break
                raw = msg.get("text")
                if raw is None:
                    raw = msg.get("bytes") or b""
                turn_to = console.receive(page, raw)
                if turn_to is not None:
                    _turn(page, turn_to)
        except WebSocketDisconnect:
            pass
        finally:
            console.leave(page)
            sender.cancel()
            if page.turning is not None:
                page.turning.cancel()

    def _turn(page, vehicle: str) -> None:
        """Turn ``page`` to ``vehicle``, asking Zenoh first whether another operator holds it
        (:func:`_other_operator`, up to 1 s in a thread of the default pool). One query at a time
        per page, and not on the page's receive loop: a flood of selects would otherwise fill the
        pool (every page's turns and joins wait behind it) or hold back the page's own inputs, its
        heartbeat. A select while one is answered waits; a later one replaces it, and the one
        replaced is counted (``superseded``): the person sees the vehicle they chose last."""
        if page.turning is not None and not page.turning.done():
            if page.wanted is not None:
                console.refuse("superseded")
            page.wanted = vehicle
            return
        page.turning = asyncio.create_task(_turning(page, vehicle))

    async def _turning(page, vehicle: str | None) -> None:
        while vehicle is not None:
            other = await _other_operator(vehicle)
            if page not in console.pages:
                return  # the page went while Zenoh answered
            console.select(page, vehicle, other)
            vehicle, page.wanted = page.wanted, None
            if vehicle == page.lane.vehicle:
                vehicle = None

    async def _other_operator(vehicle: str) -> bool:
        """Whether another operator holds the vehicle, asked off the loop (a Zenoh query)."""
        if console.lanes[vehicle].pilot is not None:
            return False  # this console flies it: the page is read-only anyway, no query needed
        with console.queries:
            return await asyncio.to_thread(console.other_operator, vehicle)

    async def _send(page):
        try:
            while True:
                await page.ready.wait()
                page.ready.clear()
                while page.roster is not None or page.queue:
                    if page.roster is not None:  # discovery's roster first (bridge.Page.roster)
                        text, page.roster = page.roster, None
                    else:
                        text = page.queue.popleft()
                    await page.ws.send_text(text)
        except (WebSocketDisconnect, RuntimeError, OSError):
            pass  # the page went; receive() ends the session

    async def favicon(request):
        return Response(status_code=204)  # none: a browser asks, and a 404 would be logged

    return Starlette(routes=[Route("/", index), Route("/status", status), Route("/favicon.ico", favicon),
                             WebSocketRoute("/ws", socket),
                             Mount("/static", StaticFiles(directory=STATIC), name="static")])
