"""The command at its edges, run as a user runs it (a process of its own): --debug after the command, a stdout
whose reader has gone, Ctrl-C at start-up and in the middle of a run, a file where a folder goes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from handdata.cli import INTERRUPTED

COMMAND = [sys.executable, "-m", "handdata.cli"]


def _run(*args, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([*COMMAND, *map(str, args)], capture_output=True, text=True, timeout=120, **kwargs)


def test_debug_goes_before_or_after_the_command(tmp_path):
    for args in (["--debug", "info", tmp_path], ["info", tmp_path, "--debug"]):
        result = _run(*args)
        assert "No such option" not in result.stderr
        assert "Traceback" in result.stderr and "no manifest" in result.stderr  # --debug shows the traceback
    plain = _run("info", tmp_path)
    assert plain.returncode == 2 and plain.stderr.count("\n") == 1 and "no manifest" in plain.stderr


def test_a_stdout_whose_reader_has_gone_ends_quietly(case_output):
    dataset, _ = case_output("h2o_val")
    read, write = os.pipe()
    os.close(read)  # `| head -1` having read its line: every write now meets a broken pipe
    try:
        for args in (["info", dataset], ["--version"], ["--help"]):
            result = subprocess.run([*COMMAND, *map(str, args)], stdout=write, stderr=subprocess.PIPE, text=True,
                                    timeout=120)
            assert (result.returncode, result.stderr) == (0, ""), args
    finally:
        os.close(write)


def test_a_file_where_the_demo_folder_goes(tmp_path):
    file = tmp_path / "notes.txt"
    file.write_text("x")
    result = _run("demo", file)
    assert result.returncode == 2
    assert result.stderr == f"error: {file}: is a file: give a folder for the demo (made if it does not exist)\n"


def _interrupt(args: list, ready) -> subprocess.CompletedProcess:
    """Start the command in a process group of its own, wait until `ready(stderr lines so far)`, then Ctrl-C the
    group (as a terminal does) and return what it did (stderr without -X importtime's lines)."""
    process = subprocess.Popen([*COMMAND[:1], "-X", "importtime", *COMMAND[1:], *map(str, args)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(process.stderr), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 120
        while not ready(lines) and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        os.killpg(process.pid, signal.SIGINT)
        process.wait(timeout=120)
        reader.join(timeout=10)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    said = [line for line in lines if not line.startswith("import time:")]
    return subprocess.CompletedProcess(args, process.returncode, process.stdout.read(), "".join(said))


def test_ctrl_c_at_start_up_is_one_line(tmp_path):
    # -X importtime writes a line per finished import: the first of typer's means the commands are loading
    result = _interrupt(["demo", tmp_path / "demo"], lambda lines: any("typer" in line for line in lines))
    assert (result.returncode, result.stderr) == (130, INTERRUPTED + "\n")


def test_ctrl_c_during_a_run_is_one_line(tmp_path):
    out = tmp_path / "demo"
    # the first conversion has begun (its output folder exists), with 2 worker processes in the group
    result = _interrupt(["demo", out, "--workers", "2"], lambda lines: (out / "arctic_p2").exists())
    assert (result.returncode, result.stderr) == (130, INTERRUPTED + "\n")
    assert not (out / "arctic_p2" / "manifest.json").exists()  # nothing written as if it had finished
