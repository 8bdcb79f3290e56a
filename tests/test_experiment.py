"""``dnpg experiment paper`` at a tiny budget and ``dnpg plot``: files exist, are complete, bad input is one line.

The experiment runs once per module (--quick --rounds 2 --seeds 1: 14 real subprocess runs, two at
a time); the plot tests draw its run directories, so no extra simulation is started.
"""
from __future__ import annotations

import json
import re
import os
import signal
import struct
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DNPG = ROOT / ".venv" / "bin" / "dnpg"
if not DNPG.exists():
    DNPG = Path(sys.executable).parent / "dnpg"

FIGURES = ["fig-1-1-dnpg-vs-central.png", "fig-1-1-forward-prob.png", "fig-1-1-batch.png",
           "fig-3-2-1-dnpg-vs-central.png", "fig-3-2-1-forward-prob.png", "fig-3-2-1-batch.png",
           "fig-3-2-1-isolation.png"]
CONFIG_LABELS = 14  # 2 centralized + 2 DNPG (paper) + 2 exploring DNPG + 3 + 3 |B| ablations + 2 isolations


def dnpg(args: list[str], timeout: float = 600, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    """Run the console script; on timeout SIGTERM it (dnpg experiment then stops its own runs), then SIGKILL."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [str(DNPG), *map(str, args)]
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)
        try:
            out, err = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
        raise AssertionError(f"{' '.join(cmd)} timed out after {timeout} s\n{out[-1500:]}\n{err[-1500:]}")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    return struct.unpack(">II", head[16:24])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("experiment") / "paper"
    args = ["experiment", "paper", "--quick", "--rounds", "2", "--seeds", "1", "--jobs", "2", "--out", out,
            "--progress-every", "5"]
    p = dnpg(args)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    return out, p, args


def test_experiment_writes_every_figure_and_the_table(tiny):
    out, p, _ = tiny
    for name in FIGURES:
        f = out / "figures" / name
        assert f.is_file() and f.stat().st_size > 5000, name
        w, h = png_size(f)
        assert w >= 800 and h >= 300, (name, w, h)
    md = (out / "results.md").read_text()
    rows = [ln for ln in md.splitlines() if ln.startswith("| 1-1 ") or ln.startswith("| 3-2-1 ")]
    assert len(rows) == CONFIG_LABELS, md
    assert all(len(re.split(r"(?<!\\)\|", r)) == 11 for r in rows), rows  # 9 cells: no bare | inside one (|B|)
    for label in ("centralized exact PG", "DNPG |B|=4", "DNPG |B|=6", "DNPG |B|=8", "DNPG |B|=10", "DNPG |B|=20",
                  "agents {1,4} isolated", "agents {2,5} isolated"):
        assert label.replace("|", "\\|") in md, label  # as a table cell
    for name in FIGURES:
        assert f"figures/{name}" in md
    res = json.loads((out / "results.json").read_text())
    assert len(res["configs"]) == CONFIG_LABELS and all(c["runs"] == 1 for c in res["configs"])
    assert all(c["rounds"] == 2 and len(c["J_final"]) == 1 for c in res["configs"])
    assert {"batch_1-1", "batch_3-2-1", "isolation_3-2-1"} <= set(res["claims"])
    assert res["meta"]["finished"] == res["meta"]["planned"] == 14
    assert "DNPG + exploration (built-in defaults)" in md
    # the paper's figures and rows run the paper's actor step; the exploring DNPG the built-in defaults as they are
    import tomllib
    for net in ("path-1-1", "path-3-2-1"):
        for tag, want in (("dnpg-K2", 0.0), ("dnpg-explore-K2", 0.01), ("dnpg-B8-K2", 0.0)):
            d = out / net / tag / "seed0"
            if d.exists():
                assert tomllib.loads((d / "config.toml").read_text())["actor"]["entropy"] == want, (net, tag)
    # every run is its own directory with a complete summary, made by the real subprocess
    for c in res["configs"]:
        assert c["J_final"][0] is not None and c["J_star"] is not None
    assert "est. time left" in p.stdout


def test_experiment_reuses_finished_runs(tiny):
    out, _, args = tiny
    summary = out / "path-3-2-1" / "dnpg-iso2-5-K2" / "seed0" / "summary.json"
    before = summary.stat().st_mtime_ns
    p = dnpg(args)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "14 already finished (reused), 0 to run" in p.stdout
    assert summary.stat().st_mtime_ns == before


def test_plot_overlays_runs(tiny, tmp_path):
    out, _, _ = tiny
    a, b = out / "path-1-1" / "dnpg-K2" / "seed0", out / "path-1-1" / "central-K2"
    png = tmp_path / "two.png"
    p = dnpg(["plot", a, b, "--label", "DNPG", "--label", "central", "--out", png])
    assert p.returncode == 0, p.stderr
    assert png_size(png) == (1500, 850) and png.stat().st_size > 20000
    # the same figure in-process: both runs are drawn and named in the legend
    from dnpg.experiments.plot import draw_runs, load_run
    fig = draw_runs([load_run(a, "DNPG"), load_run(b, "central")])
    aJ, legend_ax = fig.axes[0], fig.axes[5]
    labels = [ln.get_label() for ln in aJ.get_lines()]
    assert "DNPG" in labels and "central" in labels
    texts = [t.get_text() for t in legend_ax.get_legend().get_texts()]
    assert "DNPG" in texts and "central" in texts and any(t.startswith("J* =") for t in texts)
    one = tmp_path / "one.png"
    assert dnpg(["plot", a, "--out", one]).returncode == 0 and png_size(one) == (1500, 850)


def test_plot_bad_input(tiny, tmp_path):
    out, _, _ = tiny
    good = out / "path-1-1" / "dnpg-K2" / "seed0"
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "metrics.jsonl").write_text("")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metrics.jsonl").write_text('{"round": 0, "wall_s": 0.1}\nnot json\n')
    cases = {
        "missing": ([tmp_path / "nope"], "no such directory"),
        "not a run dir": ([tmp_path], "no metrics.jsonl"),
        "empty metrics": ([empty], "empty metrics"),
        "bad row": ([broken], "line 2 is not JSON"),
        "bad suffix": ([good, "--out", tmp_path / "x.txt"], ".png"),
        "too many labels": ([good, "--label", "a", "--label", "b"], "--label"),
    }
    with ThreadPoolExecutor(3) as pool:
        got = dict(zip(cases, pool.map(lambda c: dnpg(["plot", *c[0]], timeout=60), cases.values())))
    for name, p in got.items():
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == 2, (name, p.stderr)
        assert len(lines) == 1 and lines[0].startswith("error:") and cases[name][1] in lines[0], (name, p.stderr)
        assert "Traceback" not in p.stderr


def test_experiment_bad_out(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    p = dnpg(["experiment", "paper", "--out", f, "--rounds", "1"], timeout=60)
    assert p.returncode == 2 and p.stderr.strip().startswith("error:") and "not a directory" in p.stderr


def test_experiment_only_main_runs_the_headline_configurations(tmp_path):
    """--only main: the centralized baselines and DNPG with the scenario files' settings, nothing else; the report
    is written all the same. Started in another directory than the repository's, with a relative --out: the runs
    land there (they once went below the repository, and every run counted as failed). An unknown value is one line
    and exit 2, before anything is created."""
    out = tmp_path / "main"
    p = dnpg(["experiment", "paper", "--only", "main", "--rounds", "2", "--seeds", "1", "--jobs", "2", "--out", "main"],
             timeout=600, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    runs = sorted(str(d.relative_to(out)) for d in out.glob("path-*/*") if d.is_dir())
    assert runs == ["path-1-1/central-K2", "path-1-1/dnpg-K2", "path-1-1/dnpg-explore-K2", "path-3-2-1/central-K2",
                    "path-3-2-1/dnpg-K2", "path-3-2-1/dnpg-explore-K2"]
    assert (out / "results.md").stat().st_size > 0 and json.loads((out / "plan.json").read_text())["only"] == "main"
    bad = tmp_path / "bad"
    p = dnpg(["experiment", "paper", "--only", "ablations", "--out", bad], timeout=60)
    assert p.returncode == 2 and p.stderr.strip().startswith("error:") and "--only" in p.stderr
    assert not bad.exists()
