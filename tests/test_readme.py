"""Every command in README.md runs: `handdata demo` (the first command, after its install), then each line of the
other bash blocks in order, and each Python block, in a folder holding the demo's output, as a user would type
them. The install lines are the ones .ci/run runs (checked, not re-run here)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()
BLOCKS = re.findall(r"```(bash|python)\n(.*?)```", README, flags=re.S)


def _env() -> dict:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"  # handdata, ray: this venv's
    return env


def test_the_first_block_is_install_and_demo_then_the_ci_line():
    kind, first = BLOCKS[0]
    lines = first.strip().splitlines()
    assert kind == "bash" and lines[0] == "pip install -e . && handdata demo"
    ci = (REPO / ".ci" / "run").read_text()
    assert "grep -m1 -E '^pip install .*python -m pytest' README.md" in ci
    assert re.match(r"^pip install torch==2\.13\.0 && pip install -e \"\.\[dev,hf,torch,ray,aria\]\" && python -m pytest -q$",
                    lines[1])


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, demo_dir):
    """A folder where `handdata demo` ran: a copy of the session's run (the blocks below write into it)."""
    import shutil

    folder = tmp_path_factory.mktemp("readme")
    shutil.copytree(demo_dir, folder / "demo", symlinks=True)
    return folder


@pytest.mark.parametrize("index", [i for i, (kind, _) in enumerate(BLOCKS) if i > 0])
def test_each_block_runs(workdir, index):
    kind, body = BLOCKS[index]
    if kind == "bash":
        for line in body.strip().splitlines():
            result = subprocess.run(["bash", "-c", f"set -o pipefail; {line}"], cwd=workdir, env=_env(),
                                    capture_output=True, text=True, timeout=600)
            assert result.returncode == 0, f"{line}\n{result.stdout}\n{result.stderr}"
            assert "Traceback" not in result.stderr, line
    else:
        result = subprocess.run([sys.executable, "-c", body], cwd=workdir, env=_env(), capture_output=True,
                                text=True, timeout=600)
        assert result.returncode == 0, f"{body}\n{result.stdout}\n{result.stderr}"


def test_every_command_is_covered():
    """The README's commands are all in blocks these tests run (no command hidden in prose)."""
    inline = re.findall(r"`(handdata [a-z-]+)[^`]*`", README)
    run = " ".join(body for kind, body in BLOCKS if kind == "bash")
    for command in set(inline):
        assert command in run or command == "handdata convert SOURCE", command
