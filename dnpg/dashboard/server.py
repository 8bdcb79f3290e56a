"""``dnpg dashboard RUN_DIR``: a small aiohttp server of one run's live page.

* ``GET /?token=T``            the page (static/index.html; its scripts are vendored: the page works offline)
* ``GET /static/NAME?token=T`` its scripts and styles
* ``GET /events?token=T``      server-sent events: ``snapshot`` (everything, at connect) then ``update`` (what changed)
* ``GET /api/state?token=T``   the snapshot as JSON
* ``POST /api/control?token=T`` ``{"action": "kill"|"restart"|"isolate"|"heal"|"stop", "who"/"agents", "rounds"}``:
  the functions of dnpg.run.control that the CLI commands call, their answer (or their one-line error) as JSON

Every request without the run's token (random per server, printed with the URL as Jupyter does) gets 403. It
listens on 127.0.0.1 unless told otherwise, reads the run directory only (dnpg.dashboard.state) and polls it
every ``interval`` s, once for every connected page.
"""
from __future__ import annotations

import asyncio
import hmac
import json
import os
import secrets
import signal
import sys
from pathlib import Path

from aiohttp import web

from dnpg.dashboard.state import GONE, RunView, pid_state
from dnpg.errors import UserError

STATIC = Path(__file__).parent / "static"
ACTIONS = ("kill", "restart", "isolate", "heal", "stop")
HEADERS = {"Cache-Control": "no-store", "Referrer-Policy": "no-referrer", "X-Content-Type-Options": "nosniff",
           "Content-Security-Policy": "default-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:"}


def control(run_dir: Path, ask: dict) -> dict:
    """One control request through dnpg.run.control (the CLI's paths): ``{"ok", "answer"}`` or ``{"ok", "error"}``."""
    from dnpg.run import control as ctl
    action = ask.get("action")
    try:
        if action not in ACTIONS:
            raise UserError(f"unknown action {action!r} ({', '.join(ACTIONS)})")
        h = ctl.RunHandle(run_dir)
        agents = ask.get("agents") or ([ask["who"]] if ask.get("who") is not None else [])
        if action in ("isolate", "heal") and not agents:
            raise UserError(f"{action}: which agents?")
        if action == "kill":
            answer = ctl.kill_process(h, str(ask.get("who", "")))
        elif action == "restart":
            answer = ctl.request_restart(h, str(ask.get("who", "")))
        elif action == "isolate":
            answer = ctl.isolate_agents(h, [str(a) for a in agents], ask.get("rounds") or None)
        elif action == "heal":
            answer = ctl.heal_agents(h, [str(a) for a in agents])
        else:
            answer = ctl.stop_run(h)
        return {"ok": True, "action": action, "answer": answer}
    except UserError as e:
        return {"ok": False, "action": action, "error": str(e)}
    except (OSError, ValueError, KeyError, TypeError) as e:
        return {"ok": False, "action": action, "error": f"{type(e).__name__}: {e}"}


class Dashboard:
    def __init__(self, run_dir: Path, token: str | None = None, interval: float = 0.5, watch_pid: int | None = None):
        self.run_dir = Path(run_dir)
        self.watch_pid = watch_pid  # dnpg run --dashboard: stop when that dnpg run is gone
        self.stop = asyncio.Event()
        self.view = RunView(self.run_dir)
        self.token = token or secrets.token_urlsafe(24)
        self.interval = interval
        self.clients: set[asyncio.Queue] = set()
        self.app = web.Application(middlewares=[self._guard])
        self.app.add_routes([web.get("/", self.index), web.get("/static/{name}", self.static),
                             web.get("/events", self.events), web.get("/api/state", self.state),
                             web.post("/api/control", self.control)])
        self.app.on_startup.append(self._start_poller)
        self.app.on_shutdown.append(self._stop_poller)  # before aiohttp waits for the open handlers (SSE)

    # ---- the token ------------------------------------------------------------------------------
    @web.middleware
    async def _guard(self, request: web.Request, handler):
        given = request.query.get("token", "")
        if not hmac.compare_digest(given.encode(), self.token.encode()):
            return web.Response(status=403, text="403: this dashboard needs its token (?token=... as printed)\n",
                                headers=HEADERS)
        resp = await handler(request)
        resp.headers.update(HEADERS)
        return resp

    # ---- polling the run directory: one poller for every page ---------------------------------------
    async def _start_poller(self, app) -> None:
        self.view.poll()
        self._task = asyncio.create_task(self._poll())

    async def _stop_poller(self, app) -> None:
        self._task.cancel()
        for q in list(self.clients):
            q.put_nowait(None)

    async def _poll(self) -> None:
        while True:
            await asyncio.sleep(self.interval)
            if self.watch_pid and pid_state(self.watch_pid) in GONE:
                self.stop.set()
            if not self.clients:
                continue
            try:
                upd = self.view.poll()
            except Exception as e:  # noqa: BLE001 - a torn or odd file: the next poll reads it again
                print(f"dnpg dashboard: poll: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
                continue
            if upd is None:
                continue
            data = json.dumps(upd)
            for q in list(self.clients):
                if q.qsize() > 200:  # a page that does not read: dropped, it reconnects and gets a snapshot
                    self.clients.discard(q)
                    q.put_nowait(None)
                else:
                    q.put_nowait(data)

    # ---- handlers ---------------------------------------------------------------------------------
    async def index(self, request: web.Request) -> web.Response:
        page = (STATIC / "index.html").read_text().replace("{{TOKEN}}", self.token)
        return web.Response(text=page, content_type="text/html")

    async def static(self, request: web.Request) -> web.StreamResponse:
        name = request.match_info["name"]
        files = {p.name: p for p in STATIC.iterdir() if p.is_file()} | \
            {p.name: p for p in (STATIC / "vendor").iterdir() if p.is_file()}
        if name not in files or name == "index.html":
            raise web.HTTPNotFound()
        return web.FileResponse(files[name])

    async def state(self, request: web.Request) -> web.Response:
        self.view.poll()
        return web.json_response(self.view.snapshot())

    async def events(self, request: web.Request) -> web.StreamResponse:
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream", **HEADERS})
        await resp.prepare(request)
        q: asyncio.Queue = asyncio.Queue()
        self.view.poll()
        await resp.write(f"event: snapshot\ndata: {json.dumps(self.view.snapshot())}\n\n".encode())
        self.clients.add(q)
        try:
            while True:
                try:
                    data = await asyncio.wait_for(q.get(), 15.0)
                except asyncio.TimeoutError:
                    await resp.write(b": keep-alive\n\n")
                    continue
                if data is None:
                    break
                await resp.write(f"event: update\ndata: {data}\n\n".encode())
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        finally:
            self.clients.discard(q)
        return resp

    async def control(self, request: web.Request) -> web.Response:
        try:
            ask = await request.json()
            if not isinstance(ask, dict):
                raise ValueError
        except ValueError:
            return web.json_response({"ok": False, "error": "expected a JSON object"}, status=400)
        # blocking (send_control waits for the coordinator's Ack): a worker thread
        res = await asyncio.get_running_loop().run_in_executor(None, control, self.run_dir, ask)
        self.view.poll()
        return web.json_response(res)


def serve(run_dir: Path, host: str = "127.0.0.1", port: int = 8765, token: str | None = None,
          interval: float = 0.5, watch_pid: int | None = None) -> None:
    """Serve until SIGINT / SIGTERM (or until ``watch_pid`` is gone); prints the URL (with the token) once it listens."""
    board = Dashboard(run_dir, token, interval, watch_pid)

    async def main() -> None:
        runner = web.AppRunner(board.app, access_log=None, handle_signals=False, shutdown_timeout=2.0)
        await runner.setup()
        site = web.TCPSite(runner, host, port)
        try:
            await site.start()
        except OSError as e:
            await runner.cleanup()
            raise UserError(f"cannot listen on {host}:{port} ({e.strerror or e})") from None
        bound = runner.addresses[0][1] if runner.addresses else port
        shown = f"[{host}]" if ":" in host else host
        print(f"dnpg dashboard (pid {os.getpid()}) of {run_dir}: http://{shown}:{bound}/?token={board.token}", flush=True)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, board.stop.set)
        await board.stop.wait()
        await runner.cleanup()

    asyncio.run(main())
