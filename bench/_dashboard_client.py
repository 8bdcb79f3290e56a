"""bench/consensus.py --dashboard-too: an SSE client on the dashboard of a ``dnpg run --dashboard``.

:func:`watch` waits for RUN_DIR/logs/dashboard.log (the URL with its token), loads the page once, then reads
/events until ``stop`` is set, counting events and bytes and sampling the dashboard process's CPU time (in
total, and since the page connected: its start-up happens before ``dnpg run`` starts any other process).
"""
from __future__ import annotations

import re
import threading
import time
import urllib.request
from pathlib import Path

import psutil


def watch(run_dir: Path, stop: threading.Event, got: dict) -> None:
    log = Path(run_dir) / "logs" / "dashboard.log"
    while not stop.is_set():
        m = log.exists() and re.search(r"\(pid (\d+)\).*?(http://\S+)", log.read_text())
        if m:
            break
        time.sleep(0.05)
    else:
        return
    pid, url = int(m.group(1)), m.group(2)
    base, token = url.split("/?token=")
    got.update(events=0, bytes=0, cpu_s=0.0, pid=pid)
    try:
        proc = psutil.Process(pid)
        urllib.request.urlopen(url, timeout=30).read()  # the page, as a browser would
        with urllib.request.urlopen(f"{base}/events?token={token}", timeout=30) as r:
            while not stop.is_set():
                line = r.readline()
                if not line:
                    break
                got["bytes"] += len(line)
                got["events"] += line.startswith(b"event: ")
                try:
                    got["cpu_s"] = sum(proc.cpu_times()[:2])
                except psutil.Error:
                    pass
                got.setdefault("cpu_s_at_connect", got["cpu_s"])  # start-up (imports, first read) before this
                got["cpu_s_after_connect"] = round(got["cpu_s"] - got["cpu_s_at_connect"], 3)
    except (OSError, psutil.Error) as e:  # the run ended and the dashboard with it
        got.setdefault("ended", type(e).__name__)
