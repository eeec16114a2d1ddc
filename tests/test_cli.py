"""The CLI surface: the demo end to end, help, usage errors."""

import cv2

from handdata.shards import read_manifest


def test_demo(tmp_path, cli):
    result = cli("demo", tmp_path / "demo", "--workers", "2")
    assert result.exit_code == 0, result.output
    assert "arctic_p2: 20 frames" in result.stdout and "arctic_p1: 160 frames" in result.stdout
    assert "assemblyhands: 32 frames" in result.stdout and "visor: 11 frames" in result.stdout
    assert result.stdout.count("validate: ok") == 4
    for name in ("arctic_p2", "arctic_p1", "assemblyhands", "visor"):
        assert read_manifest(tmp_path / "demo" / name)["errors"] == []
        preview = cv2.imread(str(tmp_path / "demo" / f"{name}_preview.jpg"))
        assert preview is not None and preview.shape[1] == 4 * 320
    again = cli("demo", tmp_path / "demo")  # re-running reuses the sample and finds the shards done
    assert again.exit_code == 0


def test_help_lists_the_sources_and_commands(cli):
    result = cli("--help")
    for command in ("convert", "info", "validate", "demo"):
        assert command in result.stdout
    assert "arctic" in cli("convert", "--help").stdout


def test_usage_errors_exit_2(cli, tmp_path):
    assert cli("convert", "nosuchsource", tmp_path, tmp_path).exit_code == 2
    assert cli("convert", "arctic", tmp_path, tmp_path / "o", "--protocol", "p9").exit_code == 2
