"""Ego4D converter: stored frames against frames read independently from the video, selection rules, bad videos."""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import pyarrow as pa
import pytest

import handdata

from handdata.converters.ego4d import Options
from handdata.io.errors import HanddataError
from handdata.converters import convert
from handdata.samples.ego4d import write_ego4d_sample
from handdata.dataset.manifest import read_manifest
from handdata.quality.validate import validate

from cases import no_value


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    return write_ego4d_sample(tmp_path_factory.mktemp("ego4d") / "v2")


def table(out) -> pa.Table:
    return handdata.open(out).to_table()


def independent_frames(path, wanted: set[int]) -> dict[int, np.ndarray]:
    """Frames read one after another from the start (no seeking), as a reference."""
    capture, frames, index = cv2.VideoCapture(str(path)), {}, 0
    while wanted - set(frames):
        ok, image = capture.read()
        if not ok:
            break
        if index in wanted:
            frames[index] = image
        index += 1
    capture.release()
    return frames


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def check_frames_match_the_video(sample, t: pa.Table) -> int:
    checked = 0
    for uid in set(t.column("sequence").to_pylist()):
        rows = [r for r in t.to_pylist() if r["sequence"] == uid]
        reference = independent_frames(sample.root / "full_scale" / f"{uid}.mp4", {r["frame"] for r in rows})
        for row in rows:
            stored = cv2.imdecode(np.frombuffer(row["image"]["bytes"], np.uint8), cv2.IMREAD_COLOR)
            assert (row["image_width"], row["image_height"]) == (stored.shape[1], stored.shape[0])
            assert psnr(stored, reference[row["frame"]]) > 35, (uid, row["frame"])
            # and not the neighbouring frame: each frame's own index is drawn into it
            if row["frame"] + 1 in reference:
                assert psnr(stored, reference[row["frame"] + 1]) < psnr(stored, reference[row["frame"]])
            checked += 1
    return checked


def test_frames_chosen_by_csv(sample, tmp_path):
    uids = [v["video_uid"] for v in sample.videos]
    csv_path = tmp_path / "frames.csv"
    chosen = {uids[0]: [3, 4, 5, 77, 110], uids[2]: [0, 59]}
    csv_path.write_text("video_uid,frame\n" + "".join(f"{u},{f}\n" for u, fs in chosen.items() for f in fs))
    out = tmp_path / "out"
    convert("ego4d", sample.root, out, Options(frames=csv_path), workers=2)
    t = table(out)
    got = sorted((r["sequence"], r["frame"]) for r in t.to_pylist())
    assert got == sorted((u, f) for u, fs in chosen.items() for f in fs if not (u == uids[0] and 30 <= f < 45))
    assert check_frames_match_the_video(sample, t) == 7
    row = t.slice(0, 1).to_pylist()[0]
    assert row["sample_id"] == f"ego4d/{row['sequence']}/0/{row['frame']}"
    assert not row["right_valid"] and no_value(row["intrinsics"]) and no_value(row["right_joints_3d"])
    assert row["image"]["path"] == f"full_scale/{row['sequence']}.mp4#frame={row['frame']}"
    assert validate(out, workers=1).ok


def test_frames_chosen_by_scenario(sample, tmp_path, caplog):
    out = tmp_path / "out"
    with caplog.at_level(logging.WARNING):
        summary = convert("ego4d", sample.root, out, Options(kitchen=True, every=0.5), workers=1, on_error="skip")
    t = table(out)
    uids = [v["video_uid"] for v in sample.videos]
    by_video = {u: sorted(r["frame"] for r in t.to_pylist() if r["sequence"] == u) for u in uids}
    assert by_video[uids[0]] == [0, 15, 45, 60, 75, 90, 105]  # every 15 frames, 30 is redacted (1.0-1.5 s)
    assert by_video[uids[1]] == [0, 15, 30, 45, 60, 75]  # "BBQ’ing/picnics": the curly apostrophe matched
    assert by_video[uids[2]] == []  # "Car mechanic" is not a kitchen scenario
    assert by_video[uids[3]] == [0, 15, 30, 45]  # 60 and 75 are past the end of this short video
    counts = summary.manifest["counts"]
    assert counts["skipped"] == {"error": 2, "redacted": 1}
    assert [e["item"] for e in summary.errors] == ["frame 60", "frame 75"]
    assert "240x180, ego4d.json says 1920x1080" in caplog.text  # the decoded size wins, the mismatch is logged
    assert {(r["image_width"], r["image_height"]) for r in t.to_pylist() if r["sequence"] == uids[3]} == {(240, 180)}
    assert check_frames_match_the_video(sample, t) == 17
    meta = json.loads(t.slice(1, 1).to_pylist()[0]["meta"])
    assert meta["time_sec"] == pytest.approx(15 / 30) and meta["scenarios"]


def test_scenario_names_and_max_per_video(sample, tmp_path):
    out = tmp_path / "out"
    convert("ego4d", sample.root, out, Options(scenarios=("BBQ'ing/picnics",), every=0.1, max_per_video=4), workers=1)
    frames = sorted(table(out).column("frame").to_pylist())
    # 30 candidates every 3 frames; 4 spread evenly: candidate indices round(linspace(0, 29, 4)) = 0, 10, 19, 29
    assert frames == [0, 30, 57, 87]


def test_bad_videos_and_input(sample, tmp_path, cli):
    import shutil

    root = tmp_path / "v2"
    shutil.copytree(sample.root, root)
    broken = root / "full_scale" / f"{sample.videos[1]['video_uid']}.mp4"
    broken.write_bytes(b"not a video at all" * 100)
    # one worker: the units in order, so the broken video's error comes before the short one's ("past the end of
    # the video", by design of the sample); in a pool whichever ends first is the one a fail-fast run reports
    result = cli("convert", "ego4d", root, tmp_path / "a", "--kitchen", "--workers", "1")
    assert result.exit_code == 2 and "unreadable video" in result.stderr and str(broken) in result.stderr
    result = cli("convert", "ego4d", root, tmp_path / "b", "--kitchen", "--on-error", "skip")
    assert result.exit_code == 1
    units = {e["unit"] for e in read_manifest(tmp_path / "b")["errors"]}
    assert sample.videos[1]["video_uid"] in units
    (tmp_path / "f.csv").write_text("video_uid,frame\nabc,notanumber\n")
    result = cli("convert", "ego4d", root, tmp_path / "c", "--frames", tmp_path / "f.csv")
    assert result.exit_code == 2 and "line 2: expected video_uid,frame" in result.stderr
    (tmp_path / "g.csv").write_text("nosuchvideo,3\n")
    result = cli("convert", "ego4d", root, tmp_path / "d", "--frames", tmp_path / "g.csv")
    assert result.exit_code == 2 and "nosuchvideo: video_uid not in ego4d.json" in result.stderr
    result = cli("convert", "ego4d", root, tmp_path / "e")
    assert result.exit_code == 2 and "choose frames with --frames CSV" in result.stderr
    result = cli("convert", "ego4d", root, tmp_path / "f", "--kitchen", "--images", "reference")
    assert result.exit_code == 2 and "exist only inside the videos" in result.stderr


def test_export_images(sample, tmp_path, cli):
    out = tmp_path / "out"
    convert("ego4d", sample.root, out, Options(scenarios=("Car mechanic",), every=1.0), workers=1)
    result = cli("export-images", out, tmp_path / "exported")
    assert result.exit_code == 0
    names = (tmp_path / "exported" / "image_list.txt").read_text().split()
    t = table(out)
    assert len(names) == t.num_rows == 2
    ids = dict(line.split("\t") for line in (tmp_path / "exported" / "sample_ids.tsv").read_text().splitlines())
    for name, row in zip(names, t.to_pylist()):
        assert name.count(".") == 1 and name.endswith(".jpg") and "/" not in name  # Hands23 cuts at the first dot
        assert ids[name] == row["sample_id"]
        assert (tmp_path / "exported" / name).read_bytes() == row["image"]["bytes"]


def test_export_names_are_unique_and_stable():
    from handdata.tools.export import export_names

    ids = ["visor/P01_01/0/140", "visor__P01_01__0__140", "visor/P01_01/0/141"]
    names = export_names(ids)
    assert names["visor/P01_01/0/140"] == "visor__P01_01__0__140"  # readable when it is unique
    assert names["visor__P01_01__0__140"].startswith("visor__P01_01__0__140-")  # the second gets a hash
    assert len(set(names.values())) == 3 and export_names(ids) == names and all("." not in n for n in names.values())
    with pytest.raises(HanddataError, match="an empty sample_id"):
        export_names(["a", ""])


def test_export_images_refuses_a_file_for_a_folder(sample, tmp_path, cli):
    out = tmp_path / "out"
    convert("ego4d", sample.root, out, Options(scenarios=("Car mechanic",), every=1.0), workers=1)
    (tmp_path / "file").write_text("x")
    result = cli("export-images", out, tmp_path / "file")
    assert result.exit_code == 2 and "is a file, not a folder" in result.stderr


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
@pytest.mark.parametrize("codec", ["vp9", "h264"])
def test_every_requested_frame_is_the_frame_at_that_index(codec, tmp_path):
    """Canonical Ego4D videos are VP9 with key frames far apart (and hidden alt-ref frames); H.264 adds B-frames and
    a non-zero start time. Each stored frame must carry its own index, also after a seek across a long gap."""
    import av

    from handdata.samples.ego4d import read_barcode

    root = tmp_path / "v2"
    sample = write_ego4d_sample(root, codec=codec, videos=[(["Cooking"], (320, 240), 600, 600, (320, 240), [])])
    uid = sample.videos[0]["video_uid"]
    with av.open(str(root / "full_scale" / f"{uid}.mp4")) as container:
        stream = container.streams.video[0]
        keys = [p.pts for p in container.demux(stream) if p.is_keyframe and p.pts is not None]
        start = stream.start_time
    assert len(keys) <= 3  # key frames 240 apart: most requested frames need decoding from far back
    assert (start > 0) == (codec == "h264")
    wanted = [0, 1, 2, 5, 100, 101, 250, 251, 479, 480, 481, 599]
    (tmp_path / "frames.csv").write_text("video_uid,frame\n" + "".join(f"{uid},{f}\n" for f in reversed(wanted)))
    out = tmp_path / "out"
    convert("ego4d", root, out, Options(frames=tmp_path / "frames.csv"), workers=1)
    ds = handdata.open(out)
    assert [ds[i]["frame"] for i in range(len(ds))] == wanted
    for i in range(len(ds)):
        assert read_barcode(ds[i]["image"]) == ds[i]["frame"]
