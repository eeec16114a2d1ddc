"""The command starts light: `import handdata.cli.app` (what `handdata --help`, `handdata <cmd> --help` and every
command pay before they run) loads no converter, no OpenCV, numpy, pyarrow or torch; `handdata convert --help`
lists the sources from the registry without importing their modules. And the registry's names and summaries are
those of the converter modules, none left out."""

from __future__ import annotations

import importlib
import json
import pkgutil
import subprocess
import sys

import handdata.converters
from handdata.converters import CONVERTERS, SUMMARIES

HEAVY = ("cv2", "numpy", "pyarrow", "torch")  # and every handdata.converters.<source>


def _loaded_after(code: str) -> list[str]:
    """The modules of HEAVY and the converter modules a fresh interpreter holds after running `code`."""
    script = (f"import sys\n{code}\nimport json\n"
              "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in "
              f"{HEAVY!r} or m.startswith('handdata.converters.'))))")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.splitlines()[-1])


def test_importing_the_commands_loads_nothing_heavy():
    assert _loaded_after("import handdata.cli.app") == []


def test_help_and_the_source_list_load_no_converter():
    code = ("import contextlib, io\nfrom handdata.cli.app import run\n"
            "for args in (['--help'], ['convert', '--help']):\n"
            "    with contextlib.redirect_stdout(io.StringIO()) as out:\n"
            "        try:\n            run(args)\n        except SystemExit as exc:\n            assert exc.code == 0\n"
            "    assert 'Usage: handdata' in out.getvalue(), out.getvalue()\n"
            "    assert args == ['--help'] or 'freihand' in out.getvalue(), out.getvalue()\n")
    assert _loaded_after(code) == []


def test_the_registry_names_every_converter_module_with_its_summary():
    modules = {m.name for m in pkgutil.iter_modules(handdata.converters.__path__) if not m.name.startswith("_")}
    assert modules == set(SUMMARIES)
    for name in SUMMARIES:
        module = importlib.import_module(f"handdata.converters.{name}")
        assert CONVERTERS[name] is module
        assert module.DATASET == name
        first_paragraph = module.__doc__.strip().split("\n\n")[0]
        assert SUMMARIES[name] == " ".join(first_paragraph.split())


def test_convert_help_lists_each_source_with_its_summary(cli):
    result = cli("convert", "--help")
    assert result.exit_code == 0, result.output
    rows = [line.strip("│ ").split(" ", 1) for line in result.output.splitlines() if line.startswith("│ ")]
    listed = [name for name, *_ in rows if name in SUMMARIES]
    assert listed == list(SUMMARIES)
    text = " ".join(result.output.replace("│", " ").split())
    assert "one right hand per 224x224 image, 3D joints, K, MANO." in text  # freihand's summary, whole
