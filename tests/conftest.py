"""Shared fixtures: sample raw datasets written once per session, the real files, a CLI runner."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from handdata.cli.app import app
from handdata.samples.arctic import write_arctic_sample

REPO = Path(__file__).resolve().parents[1]
ARCTIC_FRAMES = 26  # images 10..15 of each sequence (ARCTIC's split rule: 10 .. T-11)


@pytest.fixture(scope="session")
def arctic_sample(tmp_path_factory):
    """A read-only ARCTIC tree: p1 and p2 splits, cropped and full images, processed sequences."""
    root = tmp_path_factory.mktemp("arctic") / "arctic_data" / "data"
    return write_arctic_sample(root, num_frames=ARCTIC_FRAMES, processed=True)


@pytest.fixture
def arctic_copy(arctic_sample, tmp_path):
    """A private copy of the sample tree, for tests that damage it."""
    root = tmp_path / "arctic_data" / "data"
    shutil.copytree(arctic_sample.root, root)
    return root


@pytest.fixture(scope="session")
def real_dir() -> Path:
    """The real third-party files (`HANDDATA_REAL`; CI sets it to ../shared/real)."""
    path = Path(os.environ.get("HANDDATA_REAL", REPO.parent / "shared" / "real"))
    if not path.is_dir():
        pytest.skip(f"the real third-party files are not here (HANDDATA_REAL={path} is not a folder); CI sets it")
    return path


@pytest.fixture(scope="session")
def demo_dir(tmp_path_factory) -> Path:
    """`handdata demo`'s folder, made once per session; read it, or copy what a test changes."""
    from handdata.tools.demo import run_demo

    directory = tmp_path_factory.mktemp("shared_demo") / "demo"
    result = run_demo(directory, workers=2)
    assert result.ok, [line.problems for line in result.lines]
    return directory


@pytest.fixture
def cli():
    runner = CliRunner()

    def invoke(*args: str):
        return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)

    return invoke
