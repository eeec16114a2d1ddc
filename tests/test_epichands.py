"""EpicHands: the build's filter, counted; rows against the raw pickle; the audit finds every planted error and
no clean hand; the report renders in headless Chromium."""

from __future__ import annotations

import json
import pickle
import shutil
import subprocess

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

import handdata
from handdata.quality.epichands_audit import audit_dataset
from handdata.quality.epichands_testset import build, filter_counts
from handdata.samples.epichands import write_epichands_sample

DOC_MAP = [20, 7, 6, 5, 11, 10, 9, 19, 18, 17, 15, 14, 13, 3, 2, 1, 0, 4, 8, 12, 16]  # formats/joints.md


def sample_id(name: str) -> str:
    video, frame = name.split("_frame_")
    return f"epichands/{video}/0/{int(frame[:-4])}"


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    return write_epichands_sample(tmp_path_factory.mktemp("epichands") / "raw")


@pytest.fixture(scope="module")
def built(sample, tmp_path_factory):
    out = tmp_path_factory.mktemp("epichands_out") / "out"
    build(out, sample.keypoints, sample.visor_root, sample.detections, workers=2)
    return out


def test_the_filter_is_counted_per_rule_and_side(sample, built):
    counts = filter_counts(json.loads((built / "manifest.json").read_text()))
    for side in ("right", "left"):
        expected = {k: v for k, v in sample.expected_filter[side].items() if v or k in ("annotated", "remaining",
                                                                                         "no_annotation")}
        assert counts[side] == expected, side
    assert counts["left"]["removed_fewer_than_4_visible"] == 1 and counts["left"]["removed_no_detection"] == 1
    assert counts["right"]["removed_fewer_than_4_visible"] == 1  # the hand with 3 valid joints (WildHands: sum > 3)


def test_rows_hold_the_pickles_joints_in_mano21_and_the_eval_crop(sample, built):
    raw = pickle.loads(sample.keypoints.read_bytes())
    by_name = {key.rsplit("/", 1)[-1]: entry for key, entry in raw.items()}
    ds = handdata.open(built, decode=False)
    assert len(ds) == len(by_name)  # no frame lost all its hands
    checked = 0
    for row in ds:
        name = row["image"]["path"].rsplit("/", 1)[-1]
        meta = json.loads(row["meta"])
        for side in ("right", "left"):
            entry = by_name[name].get(side)
            if entry is None:
                assert not row[f"{side}_valid"] and row[f"{side}_eval_box"] is None
                continue
            joints = np.array(entry["joints"])[DOC_MAP]
            valid = np.array(entry["joints_valid"])[DOC_MAP] > 0
            np.testing.assert_allclose(row[f"{side}_joints_2d"], joints, rtol=1e-6)
            assert (row[f"{side}_joints_valid"] == valid).all()  # as the pickle gives them, removed or kept
            if meta[side]["removed"]:
                assert not row[f"{side}_valid"] and row[f"{side}_eval_box"] is None
                continue
            assert row[f"{side}_valid"] and (row[f"{side}_joints_valid"] == valid).all()
            lo, hi = joints[valid].min(0), joints[valid].max(0)
            centre, half = (lo + hi) / 2, 1.5 * (hi - lo).max() / 2  # WildHands: 1.5 x the valid joints' box
            np.testing.assert_allclose(row[f"{side}_eval_box"], [*(centre - half), *(centre + half)], rtol=1e-5)
            assert row[f"{side}_mask"] is not None and row[f"{side}_contact"] == "none"
            checked += 1
    assert checked == 24  # 27 annotated hands: 2 with too few valid joints and 1 undetected removed


def test_the_detection_layer_labels_only_the_hands_kept(built):
    ds = handdata.open(built, layers=["hands23"], decode=False)
    for row in ds:
        for side in ("right", "left"):
            assert (row[f"{side}_det_bbox"] is not None) == row[f"{side}_valid"]
            if row[f"{side}_valid"]:
                assert row[f"{side}_match_iou"] >= 0.3
    assert ds.validate().ok


def test_unmatched_keys_are_listed(sample, tmp_path):
    entries = pickle.loads(sample.keypoints.read_bytes())
    entries["P99_99_frame_0000000001.jpg"] = next(iter(entries.values()))
    entries["not_a_frame.png"] = next(iter(entries.values()))
    keypoints = tmp_path / "hands.pkl"
    keypoints.write_bytes(pickle.dumps(entries))
    with pytest.raises(handdata.HanddataError, match="not_a_frame.png: is not"):
        build(tmp_path / "a", keypoints, sample.visor_root, workers=1)
    summary = build(tmp_path / "b", keypoints, sample.visor_root, workers=1, on_error="skip")
    reasons = sorted(f"{e['item']}: {e['reason']}" for e in summary.errors)
    assert len(reasons) == 2 and "not in this VISOR val tree" in reasons[0] and "is not (a path to)" in reasons[1]


@pytest.fixture(scope="module")
def report(sample, tmp_path_factory):
    """The audit of a set built with the paper's looser minimum (3), so that its check of WildHands' 4 is seen."""
    built = tmp_path_factory.mktemp("epichands_3") / "out"
    build(built, sample.keypoints, sample.visor_root, sample.detections, min_visible=3, workers=2)
    folder = tmp_path_factory.mktemp("report")
    audit_dataset(built, folder)
    return folder


def test_every_planted_error_is_found_and_no_clean_hand_is_flagged(sample, report):
    flags = pq.read_table(report / "flags.parquet").to_pylist()
    by_hand: dict[tuple[str, str], set[str]] = {}
    for flag in flags:
        by_hand.setdefault((flag["sample_id"], flag["side"]), set()).add(flag["code"])
    for (name, side), code in sample.planted.items():
        assert code in by_hand.get((sample_id(name), side), set()), (name, side, code, by_hand.get((sample_id(name), side)))
    clean = {(sample_id(name), side) for name, side in sample.clean}
    assert not {hand: codes for hand, codes in by_hand.items() if hand in clean}
    summary = json.loads((report / "summary.json").read_text())
    assert all(summary["checks"][code]["hands"] >= 1 for code in sample.planted.values())
    joint_flags = [f for f in flags if f["code"] == "duplicate_joint"]
    assert sorted(f["joint"] for f in joint_flags) == [5, 6]  # middle2 and middle3, planted at one place


@pytest.mark.slow
def test_the_report_renders_in_headless_chromium(report, tmp_path):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("Debian's chromium is not installed (.ci/run installs it)")
    page = (report / "report.html").read_text()
    assert page.count("<img ") >= 8 and "data:image/jpeg;base64," in page and "http" not in page.split("<body>")[1]
    shot = tmp_path / "shot.png"
    subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                    "--disable-background-networking", "--disable-component-update", "--disable-sync",
                    f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1280,2400",
                    (report / "report.html").as_uri()], check=True, capture_output=True, timeout=120)
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[:2] == (2400, 1280)
    assert image.std() > 20 and len(np.unique(image.reshape(-1, 3), axis=0)) > 500  # text, charts, photos: not blank
    blue = (np.abs(image.astype(int) - [181, 127, 74]).sum(-1) < 30).mean()  # the histogram bars (#4a7fb5, BGR)
    assert blue > 0.001
    red = (np.abs(image.astype(int) - [40, 39, 214]).sum(-1) < 40).sum()  # the thresholds' lines (#d62728)
    assert red > 50
    for words in ("Bones by finger", "red rings: flagged joints", "(px)", "hands</text>", "threshold "):
        assert words in page, words
    import pyarrow.parquet as pq

    flags = pq.read_table(report / "flags.parquet").to_pylist()
    assert flags and all(f["unit"] in ("px", "ratio", "cosine", "joints") for f in flags)
    from handdata.core.joints import MANO21_NAMES

    assert all(f["joint_name"] == (MANO21_NAMES[f["joint"]] if f["joint"] >= 0 else "hand") for f in flags)


def test_the_cli_builds_audits_and_info_prints_the_filter(sample, tmp_path, cli):
    out = tmp_path / "out"
    result = cli("epichands", "build", out, "--keypoints", sample.keypoints, "--visor", sample.visor_root,
                 "--detections", sample.detections, "--workers", "1")
    assert result.exit_code == 0, result.output
    assert "removed_no_detection" in result.stdout and "remaining" in result.stdout
    info = cli("info", out)
    assert "filter (hands)" in info.stdout and "layer hands23 (hands23)" in info.stdout
    audited = cli("epichands", "audit", out, "--report", tmp_path / "report")
    assert audited.exit_code == 0 and "24 hands checked, 7 flagged" in audited.stdout  # the 3-joint hand is removed (> 3)
