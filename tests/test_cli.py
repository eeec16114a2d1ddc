"""The CLI surface: help, usage errors (the demo: test_demo.py)."""


def test_help_lists_the_sources_and_commands(cli):
    result = cli("--help")
    for command in ("convert", "info", "validate", "demo"):
        assert command in result.stdout
    assert "arctic" in cli("convert", "--help").stdout


def test_usage_errors_exit_2(cli, tmp_path):
    assert cli("convert", "nosuchsource", tmp_path, tmp_path).exit_code == 2
    assert cli("convert", "arctic", tmp_path, tmp_path / "o", "--protocol", "p9").exit_code == 2
