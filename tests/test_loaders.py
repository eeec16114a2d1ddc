"""Loaders: crop geometry and KPE (properties and direct computations), crop pixels, exact epochs across ranks and
workers, resume, weighted mixtures, WildHands samples."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import json
from pathlib import Path

import handdata
from handdata.core import geometry
from handdata.loaders.crops import HandCrops, decode_scale
from handdata.loaders.plan import epoch_order, rank_plan, worker_positions
from handdata.samples.arctic import write_arctic_sample

torch = pytest.importorskip("torch")
from handdata.loaders.torch import FrameStream, HandCropDataset, MixtureSampler, StreamLoader  # noqa: E402

boxes = st.tuples(st.floats(-500, 2500), st.floats(-500, 2500), st.floats(4, 800), st.floats(4, 800)).map(
    lambda b: np.array([b[0], b[1], b[0] + b[2], b[1] + b[3]]))
cameras = st.tuples(st.floats(200, 3000), st.floats(200, 3000), st.floats(0, 3000), st.floats(0, 2000)).map(np.array)


@settings(max_examples=200, deadline=None)
@given(box=boxes, points=st.lists(st.tuples(st.floats(-1e3, 4e3), st.floats(-1e3, 4e3)), min_size=1, max_size=21))
def test_the_crop_transform_and_its_inverse_are_opencvs_affine_maps_of_the_corners(box, points):
    """Against OpenCV: the affine map that takes the square's corners to the crop's (getAffineTransform), its
    inverse (invertAffineTransform), and K carried as A @ K."""
    import cv2

    square = geometry.crop_box(box, 1.5)
    forward = geometry.crop_transform(square, 224)
    x0, y0, x1, y1 = square
    corners = np.float32([[x0, y0], [x1, y0], [x0, y1]])
    affine = cv2.getAffineTransform(corners, np.float32([[0, 0], [224, 0], [0, 224]])).astype(np.float64)
    uv = np.array(points)
    expected = uv @ affine[:, :2].T + affine[:, 2]
    scale = 224 / max(x1 - x0, 1)
    np.testing.assert_allclose(forward.points(uv), expected, rtol=1e-4, atol=1e-4 * max(scale, 1) * 4e3)
    back = cv2.invertAffineTransform(affine)
    # OpenCV takes the corners as float32 (7 digits): at image coordinates in the thousands its inverse is off
    # by ~1e-5 of them, which sets the tolerance (hypothesis found 0.0102 px at x ~ 2000)
    tolerance = 1e-2 * max(1.0, float(np.abs(square).max()) / 500)
    np.testing.assert_allclose(geometry.invert(forward).points(expected), expected @ back[:, :2].T + back[:, 2],
                               rtol=1e-4, atol=tolerance)
    k = np.array([900.0, 910.0, 640.0, 360.0])
    K = np.array([[k[0], 0, k[2]], [0, k[1], k[3]], [0, 0, 1]])
    carried = np.vstack([affine, [0, 0, 1]]) @ K
    np.testing.assert_allclose(forward.intrinsics(k), carried[[0, 1, 0, 1], [0, 1, 2, 2]], rtol=1e-4,
                               atol=1e-4 * max(scale, 1) * 4e3)


@settings(max_examples=200, deadline=None)
@given(box=boxes, k=cameras, factor=st.floats(0.05, 4.0))
def test_kpe_angles_do_not_change_when_the_image_is_resized_with_its_intrinsics(box, k, factor):
    resized = geometry.resize(factor)
    np.testing.assert_allclose(geometry.kpe_angles(box * factor, resized.intrinsics(k)), geometry.kpe_angles(box, k),
                               atol=1e-9)
    crop = geometry.crop_box(box, 1.5)  # nor when it is cropped: the crop's own box and carried-through K
    to_crop = geometry.crop_transform(crop, 224)
    np.testing.assert_allclose(geometry.kpe_angles(np.array([0, 0, 224, 224]), to_crop.intrinsics(k)),
                               geometry.kpe_angles(crop, k), atol=1e-9)


def test_kpe_angles_are_atan_of_the_offsets_on_the_original_image():
    rng = np.random.default_rng(0)
    for _ in range(100):
        fx, fy, cx, cy = rng.uniform(300, 1500), rng.uniform(300, 1500), rng.uniform(200, 1000), rng.uniform(200, 800)
        x0, y0 = rng.uniform(0, 1500, 2)
        x1, y1 = x0 + rng.uniform(10, 400), y0 + rng.uniform(10, 400)
        points = [((x0 + x1) / 2, (y0 + y1) / 2), (x0, y0), (x0, y1), (x1, y0), (x1, y1)]
        expected = [a for x, y in points for a in (math.atan((x - cx) / fx), math.atan((y - cy) / fy))]
        np.testing.assert_allclose(geometry.kpe_angles(np.array([x0, y0, x1, y1]), np.array([fx, fy, cx, cy])),
                                   expected, atol=1e-12)


def test_the_encoding_is_wildhands_own():
    """model.py compute_center_pos_enc / compute_corner_pos_enc, written out with torch as WildHands has it."""
    angles = np.random.default_rng(1).uniform(-1.2, 1.2, (5, 10))

    def wildhands(angle: torch.Tensor, L: int = 4) -> torch.Tensor:
        bz, c = angle.shape
        freq_expand = 2 ** torch.arange(L).unsqueeze(0).repeat(bz, 1).reshape(bz, -1, 1)
        angle_expand = angle.reshape(bz, 1, c)
        return torch.stack([torch.sin(freq_expand * angle_expand), torch.cos(freq_expand * angle_expand)],
                           dim=-1).reshape(bz, -1).float()

    t = torch.tensor(angles, dtype=torch.float64)
    expected = torch.cat([wildhands(t[:, :2]), wildhands(t[:, 2:])], dim=1).numpy()
    got = geometry.kpe_encoding(angles)
    assert got.shape == (5, 80)
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_the_dense_and_normalized_variants():
    box, k = np.array([100, 50, 324, 274.0]), np.array([800, 800, 320, 240.0])
    dense, mask = geometry.kpe_dense(np.array([20, 30, 120, 80]), k / 4, 224)  # an integer box in 224 px
    assert dense.shape == (2, 224, 224) and mask.shape == (224, 224)
    # x first: [:, i, j] is pixel (20 + i, 30 + j); the filled part is 101 x 51, zero beyond, as the mask says
    assert dense[0, 7, 10] == pytest.approx(math.atan2(20 + 7 - 80, 200), abs=1e-6)
    assert dense[1, 7, 10] == pytest.approx(math.atan2(30 + 10 - 60, 200), abs=1e-6)
    assert mask.sum() == 101 * 51 and mask[100, 50] == 1 and mask[101, 50] == 0 and mask[100, 51] == 0
    assert not dense[:, 101:, :].any() and not dense[:, :, 51:].any()
    normalized = geometry.kpe_normalized(box, (640, 480))
    assert normalized[:2] == pytest.approx([2 * (212 - 320) / 640, 2 * (162 - 240) / 640])
    assert geometry.weak_perspective_intrinsics((1920, 1080)).tolist() == [1000, 1000, 960, 540]


@pytest.fixture(scope="module")
def arctic_full(tmp_path_factory):
    """Full-resolution ARCTIC ego frames (2800x2000): crops there are decoded at a reduced scale."""
    root = tmp_path_factory.mktemp("arctic_full") / "arctic_data" / "data"
    write_arctic_sample(root, num_frames=22, splits={"train": ["s01/box_grab_01", "s01/laptop_use_02"], "val": [],
                                                     "test": []}, protocols=("p2",), image_sets=("full",), texture=True)
    out = root.parent.parent / "out"
    handdata.convert("arctic", root, out, image_set="full", workers=1)
    return out


def test_crops_against_an_independent_warp_of_the_full_decode(arctic_full):
    crops = HandCrops(arctic_full)
    ds = handdata.open(arctic_full, decode=False)
    reductions = set()
    for i in range(len(crops)):
        sample = crops[i]
        d, row, side = crops.index[i]
        data = ds[int(row)]["image"]["bytes"]
        box = sample["box"].astype(np.float64)
        full = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        s = 224 / (box[2] - box[0])
        expected = cv2.warpAffine(full, np.array([[s, 0, -box[0] * s], [0, s, -box[1] * s]]), (224, 224),
                                  flags=cv2.INTER_AREA)
        mse = np.mean((sample["image"].astype(float) - expected.astype(float)) ** 2)
        assert 10 * np.log10(255**2 / max(mse, 1e-9)) > 25, (i, sample["decode_reduce"])  # the same picture
        reductions.add(sample["decode_reduce"])
        assert sample["decode_reduce"] == decode_scale(box[2] - box[0])
        row_data = ds[int(row)]
        uv = row_data[f"{sample['side']}_joints_2d"]
        np.testing.assert_allclose(sample["joints_2d"], (uv - box[:2]) * s, rtol=1e-4, atol=1e-3)
        k = row_data["intrinsics"]
        np.testing.assert_allclose(sample["intrinsics"], [k[0] * s, k[1] * s, (k[2] - box[0]) * s, (k[3] - box[1]) * s],
                                   rtol=1e-5)
        np.testing.assert_allclose(sample["kpe_angles"], geometry.kpe_angles(box, k), atol=1e-6)
    assert max(reductions) > 1  # hands of ~500 px at 2800x2000 are decoded at 1/2


def test_the_crop_scale_is_wildhands_per_dataset(tmp_path):
    from handdata.samples.assemblyhands import write_assemblyhands_sample

    write_assemblyhands_sample(tmp_path / "ah")
    handdata.convert("assemblyhands", tmp_path / "ah", tmp_path / "out", workers=1)
    crops = HandCrops(tmp_path / "out")
    sample, row = crops[0], handdata.open(tmp_path / "out", decode=False)[int(crops.index[0, 1])]
    x0, y0, x1, y1 = row[f"{sample['side']}_bbox"]
    assert sample["box"][2] - sample["box"][0] == pytest.approx(1.75 * max(x1 - x0, y1 - y0), rel=1e-5)


def test_epoch_plan_covers_every_item_once_per_epoch():
    sizes = [7, 0, 13, 5, 21]
    n = sum(sizes)
    for world in (1, 2, 3, 4):
        seen = []
        for rank in range(world):
            plan = rank_plan(epoch_order(sizes, seed=3, epoch=1, window=6), rank, world)
            assert len(plan) == -(-n // world)
            seen += plan.items[~plan.padding].tolist()
        assert sorted(seen) == list(range(n))
    a, b = epoch_order(sizes, 3, 1), epoch_order(sizes, 3, 2)
    assert sorted(a) == sorted(b) and a.tolist() != b.tolist()
    positions = [worker_positions(10, 3, w, 2).tolist() for w in range(2)]
    assert positions == [[0, 1, 2, 6, 7, 8], [3, 4, 5, 9]]


@pytest.fixture(scope="module")
def small_arctic(tmp_path_factory):
    root = tmp_path_factory.mktemp("arctic_small") / "arctic_data" / "data"
    write_arctic_sample(root, num_frames=32, protocols=("p2",), image_sets=("cropped",))
    out = root.parent.parent / "out"
    handdata.convert("arctic", root, out, workers=1, row_group_bytes=200_000)  # several row groups per file
    return out


def _collect(stream, workers: int) -> list[tuple[int, bool, str]]:
    loader = StreamLoader(stream, num_workers=workers)
    out = []
    for batch in loader:
        out += list(zip(batch["position"].tolist(), batch["padding"].tolist(), batch["sample_id"],
                        batch["side"]))
    return out


def test_two_ranks_by_two_workers_see_every_hand_once(small_arctic):
    crops = HandCrops(small_arctic)
    expected = {(crops.datasets[0][int(r)]["sample_id"], "right" if s == 0 else "left") for _, r, s in crops.index}
    seen, per_rank = [], []
    for rank in range(2):
        stream = FrameStream(small_arctic, batch_size=4, rank=rank, world_size=2, shuffle_buffer=8)
        batches = _collect(stream, workers=2)
        per_rank.append(len(batches))
        assert [p for p, _, _, _ in batches] == list(range(len(batches)))  # in plan order, whatever the workers
        seen += [(sid, side) for _, padding, sid, side in batches if not padding]
        assert _collect(FrameStream(small_arctic, batch_size=4, rank=rank, world_size=2, shuffle_buffer=8), 1) == batches
    assert per_rank[0] == per_rank[1] == -(-len(expected) // 2)
    assert sorted(seen) == sorted(expected) and len(seen) == len(expected)  # each hand exactly once


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
def test_a_resumed_epoch_yields_exactly_the_rest(small_arctic):
    stream = FrameStream(small_arctic, batch_size=3, seed=5, shuffle_buffer=4)
    stream.set_epoch(2)
    whole = _collect(stream, workers=2)
    loader = StreamLoader(FrameStream(small_arctic, batch_size=3, seed=5, shuffle_buffer=4), num_workers=2)
    loader.stream.set_epoch(2)
    first = []
    for i, batch in enumerate(loader):
        first += batch["sample_id"]
        if i == 2:
            state = loader.state_dict()
            break
    identity = state.pop("datasets")  # which data the positions index: rows and shard checksums
    assert state == {"epoch": 2, "consumed": 9, "seed": 5, "world_size": 1, "batch_size": 3, "items": "hands"}
    import hashlib

    folder = small_arctic[0] if isinstance(small_arctic, list) else small_arctic
    manifest = json.loads((Path(folder) / "manifest.json").read_text())
    shards = hashlib.sha256("".join(s["sha256"] for s in manifest["shards"]).encode()).hexdigest()
    assert identity == [{"rows": manifest["counts"]["frames"], "shards_sha256": shards, "layers": []}]
    state["datasets"] = identity
    resumed = StreamLoader(FrameStream(small_arctic, batch_size=3, seed=5, shuffle_buffer=4), num_workers=2)
    resumed.load_state_dict(state)
    rest = [x for batch in resumed for x in zip(batch["position"].tolist(), batch["sample_id"])]
    assert [p for p, _ in rest] == list(range(9, len(whole)))
    assert first + [sid for _, sid in rest] == [sid for _, _, sid, _ in whole]


def test_a_weighted_mixture_draws_each_datasets_share(small_arctic, tmp_path):
    from handdata.samples.visor import write_visor_sample

    write_visor_sample(tmp_path / "visor", videos={"train": ["P01_01"]}, zipped=False)
    handdata.convert("visor", tmp_path / "visor", tmp_path / "v", workers=1)
    crops = HandCropDataset([small_arctic, tmp_path / "v"])
    sampler = MixtureSampler(crops, weights=[3, 1], num_samples=40, seed=1)
    indices = list(sampler)
    from_first = int(np.sum(crops.index[indices, 0] == 0))
    assert (len(indices), from_first) == (40, 30)
    sampler.set_epoch(1)
    assert list(sampler) != indices
    halves = [MixtureSampler(crops, [3, 1], 40, seed=1, rank=r, world_size=2).epoch_indices() for r in range(2)]
    assert sorted(np.concatenate(halves).tolist()) == sorted(indices)
    batch = next(iter(torch.utils.data.DataLoader(crops, batch_size=6, sampler=sampler, num_workers=0)))
    assert batch["image"].shape == (6, 224, 224, 3) and batch["kpe"].shape == (6, 80)
