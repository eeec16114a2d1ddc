"""Where handdata installs and runs: the imports its installs reach, Python 3.10's syntax and library.

Each third-party import in handdata/ and converters/ is a base dependency, or an extra's module imported only
through `handdata.core.extras.require()` (or inside `try: ... except ImportError`), so that a base install
(`pip install -e .`) never meets a missing module. `vermin -t=3.10-` (the dev extra) finds no construct newer
than Python 3.10; what it does not see (a regex compiled at import time with 3.11's possessive quantifiers) the
3.10 leg of CI sees by importing every module.
"""

from __future__ import annotations

import ast
import importlib
import importlib.metadata
import importlib.util
import pkgutil
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import handdata
from handdata.core.extras import EXTRAS

REPO = Path(__file__).resolve().parents[1]
SOURCES = [REPO / "handdata", REPO / "converters"]
# distribution -> the module it installs (pyproject's base dependencies)
BASE = {"numpy": "numpy", "opencv-python-headless": "cv2", "pandas": "pandas", "pyarrow": "pyarrow",
        "pycocotools": "pycocotools", "trimesh": "trimesh", "typer": "typer", "tqdm": "tqdm", "ijson": "ijson",
        "pyyaml": "yaml"}


def _requirements() -> tuple[set[str], dict[str, set[str]]]:
    """The installed handdata's base requirement names and, per extra, its requirement names (pyproject's)."""
    base, extras = set(), {}
    for line in importlib.metadata.requires("handdata") or []:
        name = re.match(r"[A-Za-z0-9_.\-]+", line).group(0).lower()
        extra = re.search(r"""extra\s*==\s*["']([^"']+)["']""", line)
        if extra:
            extras.setdefault(extra.group(1), set()).add(name)
        else:
            base.add(name)
    return base, extras


def _third_party_imports(path: Path) -> list[tuple[str, int, bool]]:
    """(top-level module, line, guarded) for each import of a module outside the standard library and handdata;
    guarded: inside a `try` that catches ImportError, or in a file that names the module to `require()`."""
    tree = ast.parse(path.read_text(), str(path))
    required = {node.args[0].value.split(".")[0] for node in ast.walk(tree)
                if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "require" and node.args
                and isinstance(node.args[0], ast.Constant)}
    guarded_lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try) and any(
                isinstance(h.type, ast.Name) and h.type.id in ("ImportError", "ModuleNotFoundError")
                for h in node.handlers):
            guarded_lines |= {n.lineno for stmt in node.body for n in ast.walk(stmt) if hasattr(n, "lineno")}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        for name in names:
            top = name.split(".")[0]
            if top in sys.stdlib_module_names or top == "handdata":
                continue
            found.append((top, node.lineno, node.lineno in guarded_lines or top in required))
    return found


def test_every_import_is_a_base_dependency_or_an_extra_behind_require():
    base, extras = _requirements()
    assert base == set(BASE), f"pyproject's dependencies changed: update BASE here ({sorted(base ^ set(BASE))})"
    problems = []
    for folder in SOURCES:
        for path in sorted(folder.rglob("*.py")):
            for top, line, guarded in _third_party_imports(path):
                where = f"{path.relative_to(REPO)}:{line}"
                if top in BASE.values():
                    continue
                if top not in EXTRAS:
                    problems.append(f"{where}: {top} is neither a base dependency nor in extras.EXTRAS")
                elif EXTRAS[top] not in extras:
                    problems.append(f"{where}: {top}'s extra {EXTRAS[top]!r} is not in pyproject")
                elif not guarded:
                    problems.append(f"{where}: {top} (extra {EXTRAS[top]}) imported without require()")
    assert not problems, "\n".join(problems)


def test_the_scan_sees_an_undeclared_and_an_unguarded_import(tmp_path):
    sample = tmp_path / "m.py"
    sample.write_text("import scipy.spatial\n\ndef f():\n    import torch\n\ntry:\n    import ray\nexcept ImportError:\n"
                      "    ray = None\n")
    assert _third_party_imports(sample) == [("scipy", 1, False), ("torch", 4, False), ("ray", 7, True)]


def test_every_module_imports():
    """On the 3.10 leg this is what catches a construct vermin cannot see (a 3.11-only regex at import time).
    Modules of an extra that is not installed must fail with require()'s one line, nothing else."""
    import handdata.converters

    failed = []
    modules = [*pkgutil.walk_packages(handdata.__path__, "handdata."),
               *pkgutil.walk_packages(handdata.converters.__path__, "handdata.converters.")]
    for module in (m for m in modules if not m.name.endswith("__main__")):
        try:
            importlib.import_module(module.name)
        except handdata.HanddataError as exc:
            if "pip install 'handdata[" not in str(exc):
                failed.append(f"{module.name}: {exc}")
        except Exception as exc:  # noqa: BLE001 - the test reports every failure by name
            failed.append(f"{module.name}: {type(exc).__name__}: {exc}")
    assert not failed, "\n".join(failed)


def test_no_construct_newer_than_python_3_10():
    assert importlib.util.find_spec("vermin"), "vermin is not installed: it is in the dev extra (pip install -e '.[dev]')"
    result = subprocess.run([sys.executable, "-c", "import sys, vermin; sys.exit(vermin.main())", "-t=3.10-", "--violations", "--no-tips", "--eval-annotations",
                             *map(str, SOURCES)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr


SCRIPT_WITHOUT_GUARD = '''
import sys
from pathlib import Path

import numpy as np

import handdata
import handdata.evaluation.protocol
from handdata.core.schema import fixed_list_to_numpy
from handdata.labels.hands23 import label_hands23
from handdata.samples.h2o import write_h2o_sample
from handdata.samples.hands23 import write_hands23_result

handdata.evaluation.protocol.PARALLEL_MIN_ROWS = 1  # score this small dataset in the workers as well
root = Path(sys.argv[1])
write_h2o_sample(root / "raw")
summary = handdata.convert("h2o", root / "raw", root / "h2o", split="val", workers=2)
detections = write_hands23_result(root / "h2o", root / "hands23")
label_hands23(root / "h2o", detections.result, workers=2)
table = handdata.open(root / "h2o").to_table(columns=["sample_id", "right_joints_3d"])
truth = fixed_list_to_numpy(table.column("right_joints_3d"))
handdata.write_predictions(root / "pred.parquet", table.column("sample_id").to_pylist(), right_joints_3d=truth)
report = handdata.evaluate(root / "h2o", root / "pred.parquet", workers=2)
valid = handdata.open(root / "h2o", layers=["hands23"]).validate(workers=2)
print(summary.manifest["counts"]["frames"], report["metrics"]["mpjpe_mm"]["right"], valid.ok)
'''


@pytest.mark.slow  # four stages with 2 workers each: ~5 s on a quiet machine
def test_a_script_without_a_main_guard_runs_to_the_end(tmp_path):
    """multiprocessing's workers re-import the main script (as __mp_main__): without `if __name__ == "__main__":`
    a script at top level would run again in each worker. The runner's workers do not import it (jobs.py)."""
    script = tmp_path / "tour.py"
    script.write_text(SCRIPT_WITHOUT_GUARD)
    result = subprocess.run([sys.executable, str(script), str(tmp_path / "work")], capture_output=True, text=True,
                            timeout=300, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    frames, mpjpe, valid = result.stdout.split()
    assert int(frames) > 0 and float(mpjpe) == 0.0 and valid == "True"  # the ground truth scored against itself
    assert "Traceback" not in result.stderr and "worker process died" not in result.stderr


def test_predictions_with_nulls_from_another_writer(case_output, tmp_path):
    """handdata writes NaN for "no prediction"; another writer's nulls read as the same on pyarrow >= 26, and on
    pyarrow <= 25 (the newest for Python 3.10), which cannot read them back, stop with one line saying so."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    dataset, _ = case_output("h2o_val")
    table = handdata.open(dataset).to_table(columns=["sample_id", "right_joints_3d", "right_valid"])
    truth = table.column("right_joints_3d").to_pylist()
    present = table.column("right_valid").to_pylist()
    joints = pa.array([t if p else None for t, p in zip(truth, present)], pa.list_(pa.list_(pa.float32(), 3), 21))
    pq.write_table(pa.table({"sample_id": table.column("sample_id"), "right_joints_3d": joints}), tmp_path / "p.parquet")
    if int(pa.__version__.split(".")[0]) >= 26:
        report = handdata.evaluate(dataset, tmp_path / "p.parquet", workers=1)
        right = sum(present)  # every right hand predicted (its truth), every left one missing: a null is none
        assert report["metrics"]["mpjpe_mm"]["right"] == 0.0 and report["metrics"]["mpjpe_mm"]["left"] is None
        assert report["counts"]["hands_predicted"] == right == report["counts"]["hands"] - report["counts"]["hands_missing"]
    else:
        with pytest.raises(handdata.HanddataError, match="a null in a fixed-size list, which this pyarrow cannot "
                                                         "read back: write NaN"):
            handdata.evaluate(dataset, tmp_path / "p.parquet", workers=1)
