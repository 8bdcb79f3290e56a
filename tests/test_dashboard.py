"""dnpg dashboard: the state it aggregates from a run directory, its HTTP surface (token, 403, SSE, bad input),
dnpg export tensorboard, and a live run in headless Chromium (kill agent 3 and restart it from the page)."""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from dnpg.dashboard import state as ds
from dnpg.dashboard import tfevents
from dnpg.model.config import load_scenario
from tests.e2e import DNPG, ROOT, alive, dnpg, kill_all, metrics_rows, start, wait_for
from topologies.schedule import matchings

SCENARIO = ROOT / "scenarios" / "path-3-2-1.toml"


def row(k: int, **kw) -> dict:
    r = {"round": k, "wall_s": 0.1 * k, "J": -0.17 + 0.001 * k, "J_half_width": 0.0, "grad_norm": 0.01,
         "consensus_error": 1e-3, "td_error": 0.02, "critic_s": 0.05, "rejected": {}, "rejected_by_agent": {},
         "forward_prob": [0.5] * 6, "live": [1, 2, 3, 4, 5, 6], "isolated": [], "round_s": 0.1, "stall_s": 0.0,
         "resumed": {}}
    r.update(kw)
    return r


def fake_run(tmp: Path, rows: list[dict], status: dict | None = None, partial: str = "") -> Path:
    run = tmp / "run"
    run.mkdir()
    (run / "config.toml").write_text(load_scenario(SCENARIO).to_toml())
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + partial)
    if status is not None:
        (run / "status.json").write_text(json.dumps(status))
    return run


# ---- state and aggregation (no browser, no processes) ----------------------------------------------------

def test_agent_states_running_and_finished():
    procs = [{"role": "agent", "id": i, "pid": 100 + i, "current": True} for i in range(1, 7)]
    procs.append({"role": "agent", "id": 3, "pid": 99, "current": False})  # the killed one before a restart
    ps = {101: "sleeping", 102: "sleeping", 103: None, 104: "stopped", 105: "sleeping", 106: "running", 99: "sleeping"}
    st = {"alive": [1, 2, 5, 6], "live": [1, 2, 5], "isolated": [2]}
    got = {a["id"]: a["state"] for a in ds.agent_states(6, st, procs, None, False, proc_state=ps.get)}
    assert got == {1: "live", 2: "isolated", 3: "dead", 4: "frozen", 5: "live", 6: "joining"}
    last = {"live": [1, 2, 4, 5, 6], "isolated": [5]}
    got = {a["id"]: a["state"] for a in ds.agent_states(6, st, procs, last, True, proc_state=ps.get)}
    assert got == {1: "live", 2: "live", 3: "dead", 4: "live", 5: "isolated", 6: "live"}


def test_pid_state_of_a_real_process_sleeping_stopped_zombie_gone():
    proc = subprocess.Popen(["sleep", "60"])
    try:
        wait_for(lambda: ds.pid_state(proc.pid) == "sleeping", 10, "the child asleep")
        proc.send_signal(signal.SIGSTOP)
        wait_for(lambda: ds.pid_state(proc.pid) in ds.STOPPED, 10, "the child stopped")
        proc.kill()
        wait_for(lambda: ds.pid_state(proc.pid) == "zombie", 10, "the child a zombie (not reaped yet)")
        assert ds.pid_state(proc.pid) in ds.GONE
    finally:
        proc.kill()
        proc.wait(10)
    assert ds.pid_state(proc.pid) is None and ds.pid_state(None) is None


def test_round_graph_uses_the_schedule_and_moves_dead_weight_to_the_diagonal():
    sched = matchings(6)  # {1-2,3-4,5-6} / {2-3,4-5,1-6}
    g = ds.round_graph(sched, 6, 20, k=3, live=[1, 2, 4, 5, 6], isolated=[6])
    assert g["period"] == 2 and g["phase0"] == (3 * 20) % 2
    p0 = g["phases"][0]
    assert p0["edges"] == [[1, 2, 0.5]]  # 3 is out of the round (3-4 gives up), 6 is isolated (5-6 cut)
    assert p0["self"] == [0.5, 0.5, 1.0, 1.0, 1.0, 1.0]
    p1 = g["phases"][1]
    assert p1["edges"] == [[4, 5, 0.5]] and p1["self"][1] == 1.0 and p1["self"][2] == 1.0
    W = sched.weights_at(1)  # nobody out: the schedule's own weights
    full = ds.round_graph(sched, 6, 20, 0, [1, 2, 3, 4, 5, 6], [])
    assert full["phases"][1]["edges"] == [[i + 1, j + 1, float(W[i, j])] for i in range(6) for j in range(i + 1, 6)
                                          if W[i, j] > 0]
    for p in full["phases"] + g["phases"]:  # every row of a mixing matrix sums to 1
        sums = [p["self"][i] + sum(w for a, b, w in p["edges"] if i + 1 in (a, b)) for i in range(6)]
        assert sums == pytest.approx([1.0] * 6)


def test_run_view_follows_the_files(tmp_path):
    rows = [row(0), row(1, rejected_by_agent={"3": {"bad_key": 2}}, rejected={"bad_key": 2}, reward=[1.0] * 6)]
    run = fake_run(tmp_path, rows, {"round": 2, "rounds": 10, "alive": [1, 2, 3, 4, 5, 6], "live": [1, 2, 3, 4, 5, 6],
                                    "isolated": [], "events": [{"round": 1, "event": "isolated", "agents": [2],
                                                                "at_s": 0.1}]},
                   partial='{"round": 2, "J": ')
    v = ds.RunView(run)
    upd = v.poll()
    assert [r["round"] for r in upd["rows"]] == [0, 1]  # the torn last line is not read
    assert "reward" not in upd["rows"][1] and set(upd["rows"][1]) == set(ds.ROW_FIELDS)
    assert upd["rejected_by_agent"] == {"3": {"bad_key": 2}}
    assert v.poll() is None  # nothing changed
    with open(run / "metrics.jsonl", "a") as f:
        f.write('-0.1, "stall_s": 2.5, "live": [1, 2, 4, 5, 6], "rejected_by_agent": {"3": {"bad_key": 5}}}\n')
    (run / "status.json").write_text(json.dumps({"round": 3, "rounds": 10, "alive": [1, 2, 4, 5, 6], "live": [1, 2, 4, 5, 6],
                                                 "isolated": [], "J_star": -0.1185,
                                                 "events": [{"round": 2, "event": "dead", "agents": [3], "at_s": 0.3}]}))
    (run / "process_events.jsonl").write_text(json.dumps({"round": 2, "event": "kill", "process": "agent-3", "pid": 7})
                                              + "\n")
    upd = v.poll()
    assert [r["round"] for r in upd["rows"]] == [2] and upd["status"]["J_star"] == -0.1185
    assert upd["rejected_by_agent"] == {"3": {"bad_key": 5}}
    events = [(e["round"], e["event"], e["who"]) for e in upd["timeline"]]
    assert events == [(1, "isolated", "agents 2"), (2, "dead", "agents 3"), (2, "kill", "agent-3"), (2, "stall", "")]
    assert upd["graph"]["round"] == 3 and not any(3 in e[:2] for p in upd["graph"]["phases"] for e in p["edges"])
    assert not upd["controls"]  # no run.json / processes.json: not a dnpg run, nothing to control
    assert v.snapshot()["rows"][-1]["round"] == 2
    (run / "summary.json").write_text(json.dumps({"rounds": 3, "J_star": -0.1185, "gap": 0.5, "faults": []}))
    upd = v.poll()
    assert upd["finished"] and not upd["controls"] and upd["graph"]["round"] == 2


def test_not_a_run_directory(tmp_path):
    with pytest.raises(Exception, match="not a run directory"):
        ds.RunView(tmp_path)
    p = subprocess.run([*DNPG, "dashboard", str(tmp_path), "--port", "0"], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "not a run directory" in p.stderr


# ---- the HTTP surface ------------------------------------------------------------------------------------

def _serve(run: Path, *extra: str):
    proc = subprocess.Popen([*DNPG, "dashboard", str(run), "--port", "0", *extra], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    line = proc.stdout.readline()  # blocks until it listens (or exits)
    m = re.search(r"(http://127\.0\.0\.1:\d+)/\?token=(\S+)", line)
    if not m:
        proc.kill()
        raise AssertionError(f"no URL from dnpg dashboard: {line!r} {proc.stdout.read()}")
    return proc, m.group(1), m.group(2)


def _get(url: str, data: bytes | None = None):
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"} if data else {})
    try:
        with urllib.request.urlopen(req, timeout=20) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def test_http_token_sse_and_controls_of_a_finished_run(tmp_path):
    run = fake_run(tmp_path, [row(0), row(1)], {"round": 2, "rounds": 2, "finished": True, "alive": [], "live": [],
                                                 "isolated": []})
    (run / "summary.json").write_text(json.dumps({"rounds": 2, "J_star": -0.1185, "gap": 0.9, "faults": []}))
    proc, base, token = _serve(run)
    try:
        for path in ("/", "/events", "/api/state", "/static/dashboard.js", "/static/cytoscape.min.js"):
            for q in ("", "?token=", "?token=wrong" + token):
                assert _get(base + path + q)[0] == 403, (path, q)
        assert _get(base + "/api/control", b'{"action": "stop"}')[0] == 403
        code, page = _get(f"{base}/?token={token}")
        assert code == 200 and f'content="{token}"' in page.decode()
        for name in ("uPlot.iife.min.js", "cytoscape.min.js", "dashboard.js", "dashboard.css"):
            assert _get(f"{base}/static/{name}?token={token}")[0] == 200
        assert _get(f"{base}/static/..%2Fserver.py?token={token}")[0] == 404
        code, body = _get(f"{base}/api/state?token={token}")
        st = json.loads(body)
        assert code == 200 and st["finished"] and [r["round"] for r in st["rows"]] == [0, 1]
        with urllib.request.urlopen(f"{base}/events?token={token}", timeout=20) as r:  # SSE: the snapshot first
            assert r.headers["Content-Type"].startswith("text/event-stream")
            assert r.readline() == b"event: snapshot\n"
            assert json.loads(r.readline().decode().removeprefix("data: "))["n"] == 6
        code, body = _get(f"{base}/api/control?token={token}", b'{"action": "kill", "who": "3"}')
        ans = json.loads(body)  # a directory without processes.json: the CLI's own one-line refusal
        assert code == 200 and not ans["ok"] and "not a run directory of dnpg run" in ans["error"]
        ans = json.loads(_get(f"{base}/api/control?token={token}", b'{"action": "explode"}')[1])
        assert not ans["ok"] and "unknown action" in ans["error"]
        assert _get(f"{base}/api/control?token={token}", b"[not json")[0] == 400
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)
    assert proc.returncode == 0


def test_port_in_use_is_one_line(tmp_path):
    run = fake_run(tmp_path, [row(0)])
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        p = subprocess.run([*DNPG, "dashboard", str(run), "--port", str(s.getsockname()[1])], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "cannot listen on 127.0.0.1" in p.stderr


# ---- dnpg export tensorboard ------------------------------------------------------------------------------

def read_back(tb: Path) -> dict[str, list[tuple[int, float]]]:
    """{tag: [(step, value)]} of the event files in ``tb``, as TensorBoard itself reads them."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(tb), size_guidance={"scalars": 0})  # 0: every event, no sampling
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_export_tensorboard_reads_back(tmp_path):
    rows = [row(k, J=-0.17 + 0.01 * k, grad_norm=None if k % 2 else 0.5 / (k + 1), rejected={"bad": k}) for k in range(5)]
    run = fake_run(tmp_path, rows, {"J_star": -0.1185})
    out = dnpg("export", "tensorboard", str(run), "--out", str(tmp_path / "tb")).stdout
    path = Path(out.split("wrote ", 1)[1].strip())
    assert path.parent == tmp_path / "tb" and path.name.startswith("events.out.tfevents.")
    got = read_back(tmp_path / "tb")
    want: dict[str, list[tuple[int, float]]] = {}  # what metrics.jsonl says, tag by tag
    for line in (run / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        for tag, v in tfevents.row_scalars(r, -0.1185).items():
            want.setdefault(tag, []).append((r["round"], v))
    assert sorted(got) == sorted(want)
    for tag in want:
        assert [s for s, _ in got[tag]] == [s for s, _ in want[tag]], tag
        assert [v for _, v in got[tag]] == pytest.approx([v for _, v in want[tag]], rel=1e-6), tag  # float32
    assert {"J/J", "J/J_star", "J/mc_half_width", "critic/consensus_error", "critic/td_error", "actor/grad_norm",
            "time/round_s", "time/stall_s", "faults/live_agents", "faults/isolated_agents", "faults/rejected_messages",
            *(f"forward_prob/agent_{i}" for i in range(1, 7))} == set(got)
    assert [s for s, _ in got["actor/grad_norm"]] == [0, 2, 4]  # None is not a value
    assert [v for _, v in got["faults/rejected_messages"]] == [0, 1, 2, 3, 4]
    p = dnpg("export", "tensorboard", str(tmp_path / "nothing"), check=False)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "not a run directory" in p.stderr


def test_export_tensorboard_without_tensorboardx_is_one_line(tmp_path):
    run = fake_run(tmp_path, [row(0)])
    code = "import sys; sys.modules['tensorboardX'] = None; from dnpg.cli import main; main()"  # import fails
    p = subprocess.run([sys.executable, "-c", code, "export", "tensorboard", str(run)], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2 and p.stderr == f"error: {tfevents.MISSING}\n", p.stderr
    assert not (run / "tensorboard").exists()


# ---- a live run in a real browser --------------------------------------------------------------------------

def _browser_missing() -> str | None:
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install selenium)"
    for exe in ("chromium", "chromedriver"):
        if not shutil.which(exe) and not Path(f"/usr/bin/{exe}").exists():
            return f"{exe} is not installed (apt-get install chromium chromium-driver)"
    return None


def chrome(size: str = "1400,1700"):
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service
    o = Options()
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
              "--disable-background-networking", "--disable-component-update", "--disable-sync",
              f"--user-data-dir={tempfile.mkdtemp(prefix='dnpg-chrome-')}", f"--window-size={size}"):
        o.add_argument(a)
    o.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
    return webdriver.Chrome(options=o, service=Service(shutil.which("chromedriver") or "/usr/bin/chromedriver"))


def dashboard_url(run_dir: Path, proc: subprocess.Popen, timeout: float = 60) -> tuple[str, int]:
    """The URL and pid that dnpg run --dashboard's dashboard wrote to RUN_DIR/logs/dashboard.log."""
    log = run_dir / "logs" / "dashboard.log"
    wait_for(lambda: proc.poll() is not None or (log.exists() and "?token=" in log.read_text()), timeout,
             "the dashboard's URL", interval=0.1)
    assert proc.poll() is None, f"dnpg run exited {proc.returncode}: {proc.stderr.read()[-2000:]}"
    m = re.search(r"\(pid (\d+)\).*?(http://\S+)", log.read_text())
    assert oct(log.stat().st_mode & 0o777) == "0o600"  # it holds the token
    return m.group(2), int(m.group(1))


@pytest.mark.e2e
@pytest.mark.skipif(_browser_missing() is not None, reason=str(_browser_missing()))
def test_live_run_in_chromium_kill_and_restart_agent_3(tmp_path):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait
    run_dir, board, driver = tmp_path / "run", None, None
    t0 = time.monotonic()
    proc = start("run", str(SCENARIO), "--out", str(run_dir), "--set", "train.rounds=100000", "--set", "critic.T_c=20",
                 "--set", "runtime.resend_s=1.0", "--quiet", "--dashboard", "--dashboard-port", "0")
    try:
        url, board = dashboard_url(run_dir, proc)
        wait_for(lambda: metrics_rows(run_dir) >= 3, 120, "three rounds")
        base = url.split("/?token=")[0]
        assert _get(base + "/")[0] == 403 and _get(base + "/events")[0] == 403
        assert _get(base + "/api/control", b'{"action": "kill", "who": "3"}')[0] == 403
        driver = chrome()
        driver.get(url)
        text = lambda el: driver.find_element(By.ID, el).text
        wait = lambda pred, s, what: WebDriverWait(driver, s, poll_frequency=0.1).until(lambda d: pred(), what)
        wait(lambda: text("live-count") == "6" and text("state-3") == "live", 30, "6 live agents on the page")
        r0 = int(text("round"))
        wait(lambda: int(text("round")) > r0, 30, "the round to advance on the page (pushed, no reload)")
        driver.find_element(By.ID, "kill-3").click()
        wait(lambda: text("state-3") == "dead" and text("live-count") == "5", 30, "agent 3 dead, 5 live")
        wait(lambda: "killed agent-3" in text("answers"), 10, "the kill's answer")
        assert all(text(f"state-{i}") == "live" for i in (1, 2, 4, 5, 6))
        wait(lambda: "dead" in text("timeline") and "SIGKILL" in text("timeline"), 30, "the death in the timeline")
        driver.find_element(By.ID, "restart-3").click()
        wait(lambda: "restarted agent 3" in text("answers"), 20, "the restart's answer")
        wait(lambda: text("state-3") == "live" and text("live-count") == "6", 60, "agent 3 back, 6 live")
        wait(lambda: "rejoins" in text("timeline"), 30, "the rejoin in the timeline")
        for i in (2, 5):  # isolate 2 and 5 from the page (until healed), then heal them
            driver.find_element(By.ID, f"sel-{i}").click()
        driver.find_element(By.ID, "isolate").click()
        wait(lambda: "isolated agents 2, 5 from round" in text("answers"), 20, "the isolation's answer")
        wait(lambda: text("state-2") == text("state-5") == "isolated", 30, "agents 2 and 5 isolated")
        driver.find_element(By.ID, "heal").click()
        wait(lambda: "healed agents 2, 5 from round" in text("answers"), 20, "the heal's answer")
        wait(lambda: text("state-2") == text("state-5") == "live", 30, "agents 2 and 5 linked again")
        shot = tmp_path / "dashboard-live.png"
        driver.save_screenshot(str(shot))
        assert shot.stat().st_size > 10000
        assert "stopping after round" in dnpg("stop", str(run_dir)).stdout
        proc.wait(60)
        assert proc.returncode == 0, proc.stderr.read()
        wait_for(lambda: not alive(board), 10, "the dashboard to stop with dnpg run")
    finally:
        if driver is not None:
            driver.quit()
        kill_all(run_dir, proc)
        if board is not None and alive(board):
            os.kill(board, signal.SIGKILL)
    assert time.monotonic() - t0 < 90
