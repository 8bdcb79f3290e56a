"""The architecture is checked, not hoped for: pyproject.toml's import contracts hold (lint-imports), and they
fail on exactly the kinds of import they forbid (an upward import, a cycle, a role importing another role)."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LINT = Path(sys.executable).parent / "lint-imports"
PACKAGES = ("dnpg", "agent", "envserver", "coordinator", "topologies")


def lint(tree: Path) -> subprocess.CompletedProcess:
    """lint-imports with the project's contracts on the packages under ``tree`` (they shadow the installed ones)."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    return subprocess.run([str(LINT), "--config", str(ROOT / "pyproject.toml"), "--no-cache"], cwd=tree, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture()
def tree(tmp_path):
    for p in PACKAGES:
        shutil.copytree(ROOT / p, tmp_path / p, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def test_the_contracts_hold():
    got = lint(ROOT)
    assert got.returncode == 0, got.stdout[-3000:]
    assert "7 kept, 0 broken" in got.stdout


@pytest.mark.parametrize("module,line,contract", [
    ("agent/core.py", "import dnpg.net.node", "layers"),                       # a core importing its shell's net
    ("dnpg/model/problem.py", "import dnpg.wire.routes", "layers"),           # the model importing the wire
    ("dnpg/experiments/plan.py", "import dnpg.experiments.runner", "no import cycles"),
    ("envserver/sampler.py", "import coordinator.isolation", "never import each other"),
    ("dnpg/wire/routes.py", "import zenoh", "never touch the network"),
    ("dnpg/run/launcher.py", "import dnpg.dashboard.state", "layers"),       # dnpg run starts it as a command
    ("agent/core.py", "import pettingzoo", "the environment packages only below"),  # an agent and the env
    ("agent/steps.py", "import dnpg.envs.pettingzoo", "the environment packages only below"),
    ("coordinator/core.py", "import mpe2", "the environment packages only below"),
    ("dnpg/model/features.py", "import gymnasium", "the model, the wire and the store never import"),
    ("dnpg/envs/path.py", "import envserver.core", "layers"),                 # the envs sit below the envserver
    ("dnpg/kernels/critic.py", "import dnpg.model.networks", "layers"),        # the kernels sit below the model
    ("agent/steps.py", "import torch", "no role imports torch"),               # numerics in torch: CPU-dependent bits
    ("dnpg/model/features.py", "import torch", "no role imports torch"),
])
def test_a_forbidden_import_breaks_its_contract(tree, module, line, contract):
    path = tree / module
    path.write_text(path.read_text() + f"\n{line}  # injected by the test\n")
    got = lint(tree)
    assert got.returncode != 0, got.stdout[-2000:]
    broken = got.stdout.split("Broken contracts", 1)[1]
    assert contract in broken, broken[:2000]
