"""`handdata overlap`: planted shared frames are found (same frame by identity, identical bytes, a re-encoded copy),
disjoint datasets share nothing."""

from __future__ import annotations

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from handdata.converters import epichands, visor
from handdata.evaluation.overlap import overlap, perceptual_hash
from handdata.converters import convert
from handdata.samples.epichands import write_epichands_sample
from handdata.samples.visor import write_visor_sample


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    base = tmp_path_factory.mktemp("overlap")
    write_epichands_sample(base / "e", frames_per_video=3)
    convert("epichands", base / "e" / "visor", base / "epichands",
            epichands.Options(keypoints=base / "e" / "epic_hands" / "hands_5000.pkl",
                              detections=base / "e" / "hands23" / "result.json"), workers=1)
    convert("visor", base / "e" / "visor", base / "visor_val", visor.Options(split="val"), workers=1)  # the same frames
    clean = write_visor_sample(base / "t0", zipped=False, videos={"train": ["P02_03"]})
    convert("visor", clean.root, base / "visor_train", visor.Options(split="train"), workers=1)
    planted = write_visor_sample(base / "t1", zipped=False, videos={"train": ["P02_03"]})
    train_images = sorted((planted.root / "GroundTruth-SparseAnnotations" / "rgb_frames" / "train").rglob("*.jpg"))
    eval_images = sorted((base / "e" / "visor" / "GroundTruth-SparseAnnotations" / "rgb_frames" / "val").rglob("*.jpg"))
    train_images[0].write_bytes(eval_images[0].read_bytes())  # the very file
    picture = cv2.imdecode(np.frombuffer(eval_images[1].read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    ok, reencoded = cv2.imencode(".jpg", picture, [cv2.IMWRITE_JPEG_QUALITY, 55])  # the same picture, other bytes
    train_images[1].write_bytes(reencoded.tobytes())
    convert("visor", planted.root, base / "visor_train_planted", visor.Options(split="train"), workers=1)
    return base, (train_images[0].name, eval_images[0].name), (train_images[1].name, eval_images[1].name)


def _frame_of(name: str) -> str:  # P02_03_frame_0000000140.jpg -> visor/P02_03/.../140
    return str(int(name.rsplit("_", 1)[1].split(".")[0]))


def test_visor_val_and_epichands_share_every_frame_by_identity(datasets, tmp_path):
    base, _, _ = datasets
    report = overlap([base / "visor_val"], [base / "epichands"], out=tmp_path / "shared.parquet", workers=2)
    pair = report.pairs[0]
    assert pair.counts["identity"] == pair.eval_rows > 0  # EpicHands is built on VISOR val
    assert pair.counts["bytes"] == pair.eval_rows and pair.eval_rows_shared == pair.eval_rows
    table = pq.read_table(tmp_path / "shared.parquet").to_pylist()
    identity = [r for r in table if r["kind"] == "identity"]
    assert all(r["train_sample_id"].split("/", 1)[1] == r["eval_sample_id"].split("/", 1)[1] for r in identity)


def test_planted_copies_are_found_by_bytes_and_by_picture(datasets, tmp_path, cli):
    base, same_file, reencoded = datasets
    report = overlap([base / "visor_train_planted"], [base / "epichands"], out=tmp_path / "s.parquet", workers=1)
    pair = report.pairs[0]
    assert pair.counts == {"identity": 0, "bytes": 1, "perceptual": 1}
    rows = {r["kind"]: r for r in pq.read_table(tmp_path / "s.parquet").to_pylist()}
    assert rows["bytes"]["train_sample_id"].endswith("/" + _frame_of(same_file[0]))
    assert rows["bytes"]["eval_sample_id"].endswith("/" + _frame_of(same_file[1]))
    assert rows["perceptual"]["eval_sample_id"].endswith("/" + _frame_of(reencoded[1])) and rows["perceptual"]["hamming"] <= 4
    result = cli("overlap", base / "visor_train_planted", "--against", base / "epichands", "--out", tmp_path / "c.parquet")
    assert result.exit_code == 1 and "shared ids" in result.output, result.output


def test_disjoint_datasets_share_nothing(datasets, tmp_path, cli):
    base, _, _ = datasets
    report = overlap([base / "visor_train"], [base / "epichands", base / "visor_val"], out=tmp_path / "n.parquet")
    assert not report.overlaps and [p.counts for p in report.pairs] == [{"identity": 0, "bytes": 0, "perceptual": 0}] * 2
    result = cli("overlap", base / "visor_train", "--against", base / "epichands", "--out", tmp_path / "n2.parquet")
    assert result.exit_code == 0 and "no shared frames" in result.output, result.output
    result = cli("overlap", base / "visor_train", base / "epichands")
    assert result.exit_code == 2 and "--against" in result.stderr


def _scene(rng) -> np.ndarray:
    """A kitchen-like frame: a lit gradient, counter and cupboard blocks, a skin-coloured blob, fine texture."""
    h, w = 360, 640
    image = np.tile(np.linspace(60, 180, w, dtype=np.float32), (h, 1))
    for _ in range(6):
        x, y = rng.integers(0, w - 100), rng.integers(0, h - 80)
        image[y:y + rng.integers(40, 120), x:x + rng.integers(60, 200)] = rng.uniform(20, 230)
    cv2.ellipse(image, (int(rng.integers(100, 540)), int(rng.integers(80, 280))), (60, 35), 20, 0, 360, 200, -1)
    image += rng.normal(0, 6, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def test_the_perceptual_hash_survives_reencoding_and_tells_scenes_apart():
    rng = np.random.default_rng(0)
    def hash_of(image, quality):
        data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])[1]
        return perceptual_hash(cv2.imdecode(data, cv2.IMREAD_REDUCED_GRAYSCALE_8))
    for _ in range(10):
        scene, other = _scene(rng), _scene(rng)
        (a, ta), (b, tb), (c, tc) = hash_of(scene, 95), hash_of(scene, 40), hash_of(other, 95)
        assert bin(a ^ b).count("1") <= 4 and np.abs(ta.astype(int) - tb).max() <= 12
        assert bin(a ^ c).count("1") > 4 or np.abs(ta.astype(int) - tc).max() > 12  # another scene is not a copy
