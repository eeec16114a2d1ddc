"""Shared fixtures: sample raw datasets written once per session, the real files, a CLI runner."""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path

import pyarrow.fs as pafs
import pytest
from typer.testing import CliRunner

from handdata.cli.app import app
from handdata.dataset import store as store_module
from handdata.samples.arctic import write_arctic_sample

REPO = Path(__file__).resolve().parents[1]
ARCTIC_FRAMES = 26  # images 10..15 of each sequence (ARCTIC's split rule: 10 .. T-11)


def _run_folder(tmp_path_factory) -> Path:
    """The pytest run's own folder: under pytest-xdist, the one above each worker's."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@contextlib.contextmanager
def _run_lock(tmp_path_factory, name: str):
    """An exclusive lock among this run's xdist workers (a file lock in the run's folder)."""
    import fcntl

    with open(_run_folder(tmp_path_factory) / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


@pytest.fixture(scope="module")
def ray_alone(tmp_path_factory):
    """Ray on this machine for the module alone: `ray stop` (docs/cluster.md) ends every Ray process of the machine,
    and a test that counts Ray processes would see another worker's, so the xdist workers take turns."""
    with _run_lock(tmp_path_factory, "ray"):
        yield


@pytest.fixture
def ray_turn(tmp_path_factory):
    """ray_alone for one test."""
    with _run_lock(tmp_path_factory, "ray"):
        yield


def _once_per_run(tmp_path_factory, name: str, make):
    """make(folder) run once per pytest run, its value returned to every caller: under pytest-xdist the workers
    share it (the first to take the lock makes it, the others wait, then read its pickled value). For read-only
    sample trees and conversions that several test files read (each is seconds of CPU)."""
    import pickle

    shared = _run_folder(tmp_path_factory)
    folder, value = shared / name, shared / f"{name}.pickle"
    with _run_lock(tmp_path_factory, name):
        if not value.is_file():
            folder.mkdir(exist_ok=True)
            made = make(folder)
            value.write_bytes(pickle.dumps(made))
            return made
    return pickle.loads(value.read_bytes())


@pytest.fixture(scope="session")
def arctic_sample(tmp_path_factory):
    """A read-only ARCTIC tree: p1 and p2 splits, cropped images, processed sequences (the full-resolution images,
    2800x2000, are written only by the test that reads them: tests/test_arctic.py)."""
    return _once_per_run(tmp_path_factory, "arctic", lambda folder: write_arctic_sample(
        folder / "arctic_data" / "data", num_frames=ARCTIC_FRAMES, processed=True, image_sets=("cropped",)))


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
def demo_run(tmp_path_factory) -> tuple[Path, str]:
    """`handdata demo DIR --workers 2` run once per pytest run (all workers), as a user runs it: (DIR, what it
    printed). Read it, or copy what a test changes."""
    import subprocess
    import sys

    def run(folder: Path) -> tuple[Path, str]:
        result = subprocess.run([sys.executable, "-m", "handdata.cli", "demo", str(folder / "demo"), "--workers", "2"],
                                capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stdout + result.stderr
        return folder / "demo", result.stdout

    return _once_per_run(tmp_path_factory, "shared_demo", run)


@pytest.fixture(scope="session")
def demo_dir(demo_run) -> Path:
    return demo_run[0]


@pytest.fixture(scope="session")
def case_output(tmp_path_factory):
    """`case_output(name)` -> (out, root) of tests/cases.py's case, converted once per pytest run (read only)."""
    from cases import convert_case

    done: dict[str, tuple[Path, Path]] = {}

    def get(name: str) -> tuple[Path, Path]:
        if name not in done:
            done[name] = _once_per_run(tmp_path_factory, f"case_{name}", lambda folder: convert_case(name, folder))
        return done[name]

    return get


@pytest.fixture
def cli():
    runner = CliRunner()

    def invoke(*args: str):
        return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)

    return invoke


@pytest.fixture
def object_store(monkeypatch):
    """A `test://` scheme served by pyarrow's SubTreeFileSystem over local disk: the store path a remote OUT
    (s3://, gs://) takes (uploads of .partial objects then moves, a lock object), with files one can look at."""
    real = store_module._from_uri

    def from_uri(uri):
        if uri.startswith("test://"):
            return pafs.SubTreeFileSystem("/", pafs.LocalFileSystem()), uri[len("test://"):]
        return real(uri)

    monkeypatch.setattr(store_module, "_from_uri", from_uri)


# The longest test files first (each a minute to a quarter of a minute on 2 cores, by a whole-suite run), so that
# the short ones fill in at the end: pytest-xdist's `--dist loadfile` hands the files out in the order they are
# collected (with its reordering by number of tests turned off, below: that put files of few, long tests last, where
# one core finished them while the other idled). Each file's own tests keep their order.
# xdist gives each worker two files at the start: test_readme and test_ray on one (its docs/cluster.md block and
# test_ray take turns with Ray: on two workers at once one would wait), test_demo and test_wildhands on the other.
LONGEST_FIRST = ["test_readme.py", "test_demo.py", "test_ray.py", "test_wildhands.py", "test_dataset.py",
                 "test_eval_scale.py", "test_fuzz.py", "test_train_example.py", "test_epichands.py", "test_hot3d_core.py",
                 "test_cli_edges.py", "test_s3.py", "test_ego4d.py", "test_loaders.py", "test_outdir.py",
                 "test_attacks.py", "test_contract.py", "test_fuzz_surfaces.py", "test_run.py", "test_compat.py",
                 "test_hamer_export.py"]


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # a stable sort


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist: as --no-loadscope-reorder
        config.option.loadscopereorder = False
