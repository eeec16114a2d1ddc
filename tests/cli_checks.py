"""How a test checks a refused command: its exit code, and one line on stderr holding every given needle."""

from __future__ import annotations


def one_line(result, code: int, *needles: str) -> None:
    assert result.exit_code == code, (result.exit_code, result.output)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def one_line_exit_2(result, *needles: str) -> None:
    one_line(result, 2, *needles)
