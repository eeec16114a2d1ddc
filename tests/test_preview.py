"""`handdata preview`: the sheet against its own tile list and the rows it names, and as a browser shows it."""

from __future__ import annotations

import json
import shutil
import subprocess

import cv2
import numpy as np
import pytest

import handdata


def test_the_sheet_keeps_aspects_draws_what_the_rows_know_and_has_a_legend(demo_dir, tmp_path, cli):
    out = tmp_path / "visor.png"
    result = cli("preview", demo_dir / "visor", "--out", out, "--n", "6", "--layers", "hands23")
    assert result.exit_code == 0, result.output
    sheet = cv2.imread(str(out))
    tiles = json.loads(out.with_suffix(".json").read_text())["tiles"]
    data = handdata.open(demo_dir / "visor", decode=False)
    ids = [data[int(i)]["sample_id"] for i in np.unique(np.linspace(0, len(data) - 1, 6).round().astype(int))]
    assert [t["sample_id"] for t in tiles] == ids  # evenly taken, in order
    for tile in tiles:
        x0, y0, x1, y1 = tile["box"]
        row = data[ids.index(tile["sample_id"])] if False else next(
            data[i] for i in range(len(data)) if data[i]["sample_id"] == tile["sample_id"])
        aspect = row["image_width"] / row["image_height"]
        assert abs((x1 - x0) / (y1 - y0) - aspect) < 0.02 * aspect + 2 / (y1 - y0)  # the image's own aspect
        part = sheet[y0:y1, x0:x1]
        assert (part.max(-1) < 8).mean() < 0.10  # no letterbox bars
        orange = (np.abs(part.astype(int) - [0, 140, 255]).sum(-1) < 60).mean()  # the right hand's colour
        if row["right_valid"]:
            assert orange > 0.0002, tile["sample_id"]
    legend = sheet[:34]
    assert (np.abs(legend.astype(int) - [0, 140, 255]).sum(-1) < 60).any()  # the right hand's swatch
    assert (np.abs(legend.astype(int) - [80, 220, 80]).sum(-1) < 60).any()  # the layer's swatch


def test_a_bad_preview_request_is_one_line(demo_dir, tmp_path, cli):
    result = cli("preview", demo_dir / "visor", "--out", tmp_path / "x.gif")
    assert result.exit_code == 2 and ".png or .jpg" in result.stderr
    result = cli("preview", demo_dir / "visor", "--out", tmp_path / "x.png", "--layers", "hand23")
    assert result.exit_code == 2 and "no label layer 'hand23'" in result.stderr


@pytest.mark.slow
def test_the_sheet_in_headless_chromium(demo_dir, tmp_path):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("Debian's chromium is not installed (.ci/run installs it)")
    from handdata.tools.preview import preview

    summary = preview(demo_dir / "egoexo4d", tmp_path / "sheet.png", n=8)
    page = tmp_path / "page.html"
    page.write_text(f'<html><body style="margin:0;background:#fff"><img src="{summary.path.name}"></body></html>')
    shot = tmp_path / "shot.png"
    sheet = cv2.imread(str(summary.path))
    subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                    "--disable-background-networking", "--disable-component-update", "--disable-sync",
                    f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}",
                    f"--window-size={sheet.shape[1]},{sheet.shape[0]}", page.as_uri()],
                   check=True, capture_output=True, timeout=120)
    shown = cv2.imread(str(shot))
    assert shown is not None and shown.shape[:2] == sheet.shape[:2]
    assert (np.abs(shown[:34].astype(int) - [0, 140, 255]).sum(-1) < 60).any()  # the legend, as the browser shows it
    for tile in summary.tiles:
        x0, y0, x1, y1 = tile["box"]
        assert (shown[y0:y1, x0:x1].max(-1) < 8).mean() < 0.10, tile["sample_id"]
