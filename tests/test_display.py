"""The progress display (dnpg.run.display): plain timestamped lines when stderr is not a terminal, nothing with
--quiet, and rich's bar (rate, time left, the live fields) in a pseudo-terminal."""
from __future__ import annotations

import fcntl
import io
import os
import re
import select
import struct
import subprocess
import termios
import time

from dnpg.run.display import Display
from tests.e2e import DNPG, ROOT, dnpg

S11 = ROOT / "scenarios" / "path-1-1.toml"
LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d sim path-1-1 (\d+)/(\d+) \d+\.\d rounds/s eta (\d+s|-)( J=\S+)?$")


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_plain_lines_every_few_seconds_and_the_last():
    buf, clock = io.StringIO(), Clock()
    d = Display(10, "sim path-1-1", stream=buf, every_s=5.0, clock=clock)
    assert not d.tty
    for done, t in ((1, 101.0), (2, 102.0), (3, 106.5), (4, 107.0), (10, 108.0)):
        clock.t = t
        d.update(done, J="-0.10965")
    d.close()
    lines = buf.getvalue().splitlines()
    assert [LINE.match(x).group(1) for x in lines] == ["1", "3", "10"]  # the first, one 5 s later, and the end
    assert lines[1].endswith("3/10 0.5 rounds/s eta 15s J=-0.10965")


def test_disabled_writes_nothing():
    buf = io.StringIO()
    d = Display(3, "sim x", enabled=False, stream=buf)
    for k in range(1, 4):
        d.update(k, J="1")
    d.close()
    assert buf.getvalue() == ""


def test_sim_through_a_pipe_and_quiet(tmp_path):
    p = dnpg("sim", str(S11), "--out", str(tmp_path / "a"), "--set", "train.rounds=5")
    lines = p.stderr.splitlines()
    assert lines and all(LINE.match(x) for x in lines), p.stderr
    assert LINE.match(lines[-1]).group(1, 2) == ("5", "5") and "\x1b" not in p.stderr
    q = dnpg("sim", str(S11), "--out", str(tmp_path / "b"), "--set", "train.rounds=5", "--quiet")
    assert q.stderr == ""


def test_sim_in_a_terminal_draws_the_bar(tmp_path):
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 10, 120, 0, 0))  # 10 rows, 120 columns
    env = {k: v for k, v in os.environ.items() if k not in ("NO_COLOR", "FORCE_COLOR", "TTY_COMPATIBLE", "COLUMNS")}
    env["TERM"] = "xterm-256color"
    out, proc = bytearray(), None
    try:
        proc = subprocess.Popen([*DNPG, "sim", str(S11), "--out", str(tmp_path / "a"), "--set", "train.rounds=5"],
                                cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=slave, env=env)
        os.close(slave)
        slave = -1
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # read until the child closes the terminal (EOF / EIO on Linux)
            if select.select([master], [], [], 1.0)[0]:
                try:
                    chunk = os.read(master, 65536)
                except OSError:
                    break
                if not chunk:
                    break
                out += chunk
            elif proc.poll() is not None:
                break
        assert proc.wait(timeout=max(1.0, deadline - time.monotonic())) == 0
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(10)
        os.close(master)
        if slave >= 0:
            os.close(slave)
    text = out.decode(errors="replace")
    assert "\x1b[?25l" in text and "\x1b[?25h" in text  # rich's live display: cursor hidden, then shown again
    final = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", text).replace("\r", "\n").splitlines()
    bar = [x for x in final if "5/5" in x][-1]
    assert re.search(r"sim path-1-1 ━+ +5/5 \d+\.\d rounds/s \d+:\d\d:\d\d eta \d+:\d\d:\d\d J=-0\.\d{5}", bar), bar
    assert not any(LINE.match(x.strip()) for x in final)  # no plain line on a terminal
