"""PyTorch datasets over handdata shards (the `torch` extra): hand crops, a streaming loader with exact epochs.

- `HandCropDataset`: map-style, one sample per valid hand (`loaders.crops.HandCrops`), for a DataLoader with
  shuffle or a sampler. `MixtureSampler` draws an epoch from several datasets by weight (WildHands' mix of
  ARCTIC, AssemblyHands and EPIC), equal counts per DDP rank.
- `FrameStream`: an IterableDataset whose unit of work is a (file, row group): each epoch a seeded permutation,
  a deterministic shuffle buffer, equal sample counts on every rank (padding marked), batches striped over the
  DataLoader's workers (`loaders.plan`), so that every sample appears exactly once per epoch and a saved state
  resumes on exactly the samples that were left. Items are hands (a crop sample each) or frames (WildHands'
  (inputs, targets, meta_info) by default).
- `StreamLoader`: a DataLoader that counts what it yielded, for `state_dict()` / `load_state_dict()`.

`offsets=(-2, -1, 0)` makes every item a temporal window (loaders.crops for hands; for frames each row's
neighbours in its sequence and camera through the transform, collated along a first axis, with `is_pad`).
`prefetch` items are read ahead in threads (pyarrow, libjpeg and OpenCV release the GIL): a dataset on an object
store streams while the model trains; the items come out in the plan's order whatever the threads do.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from handdata.core.extras import require

torch = require("torch", "handdata.loaders.torch")
from torch.utils.data import DataLoader, Dataset as TorchDataset, IterableDataset, Sampler, get_worker_info  # noqa: E402

from handdata.dataset.open import Dataset
from handdata.loaders.crops import HandCrops
from handdata.loaders.plan import epoch_order, rank_plan, worker_positions
from handdata.core.schema import SIDES


def distributed_rank_and_size() -> tuple[int, int]:
    """(rank, world size) from torch.distributed when it is initialised, else RANK / WORLD_SIZE, else (0, 1)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


class HandCropDataset(HandCrops, TorchDataset):
    """Map-style hand crops (see loaders.crops.HandCrops); samples are dicts of numpy arrays that default_collate
    turns into tensors."""


class MixtureSampler(Sampler[int]):
    """An epoch of `num_samples` indices into a HandCrops over several datasets, each dataset's share by
    `weights` (largest remainder), drawn from that dataset's own permutation (cycled when the share is larger),
    shuffled together; the rank's equal part (padded with repeats) when `world_size` > 1."""

    def __init__(self, crops: HandCrops, weights: Sequence[float], num_samples: int | None = None, seed: int = 0,
                 rank: int | None = None, world_size: int | None = None):
        if len(weights) != len(crops.datasets) or min(weights) < 0 or sum(weights) <= 0:
            raise ValueError(f"one non-negative weight per dataset ({len(crops.datasets)}), not all zero")
        self.groups = [np.flatnonzero(crops.index[:, 0] == d) for d in range(len(crops.datasets))]
        self.weights = np.asarray(weights, dtype=np.float64) / np.sum(weights)
        self.num_samples = num_samples or len(crops)
        self.seed, self.epoch = seed, 0
        default_rank, default_size = distributed_rank_and_size()
        self.rank = default_rank if rank is None else rank
        self.world_size = default_size if world_size is None else world_size

    def shares(self) -> np.ndarray:
        raw = self.weights * self.num_samples
        shares = np.floor(raw).astype(int)
        for i in np.argsort(-(raw - shares))[: self.num_samples - shares.sum()]:
            shares[i] += 1
        return shares

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def epoch_indices(self) -> np.ndarray:
        rng = np.random.default_rng([self.seed, self.epoch])
        picks = []
        for group, share in zip(self.groups, self.shares()):
            if share and not len(group):
                raise ValueError("a dataset with a positive weight has no hands")
            if share:
                cycle = np.concatenate([rng.permutation(group) for _ in range(-(-share // len(group)))])
                picks.append(cycle[:share])
        order = rng.permutation(np.concatenate(picks)) if picks else np.zeros(0, np.int64)
        return rank_plan(order, self.rank, self.world_size).items

    def __iter__(self) -> Iterator[int]:
        return iter(self.epoch_indices().tolist())

    def __len__(self) -> int:
        return -(-self.num_samples // self.world_size)


class FrameStream(IterableDataset):
    """Streaming over one or more datasets, exactly once per epoch (see the module docstring and loaders.plan).

    `items`: "hands" (a HandCrops sample per valid hand) or "frames" (`transform(row, dataset)` per row; by
    default WildHands' (inputs, targets, meta_info) of the pose task; a transform with `wants_rng` also gets a
    generator seeded by (seed, epoch, item), for augmentation). `batch_size` must be the DataLoader's: batches, not
    samples, are what workers take turns on. Each sample carries `padding` (a repeat that evens out the ranks)
    and `position` (its place in the rank's epoch)."""

    def __init__(self, datasets: Dataset | str | Path | Sequence, items: str = "hands", layers: Sequence[str] = (),
                 batch_size: int = 32, seed: int = 0, shuffle: bool = True, shuffle_buffer: int = 1024,
                 rank: int | None = None, world_size: int | None = None, transform: Callable | None = None,
                 offsets: Sequence[int] | None = None, prefetch: int = 16, **crop_options):
        if items not in ("hands", "frames"):
            raise ValueError(f"items must be hands or frames, got {items!r}")
        self.prefetch = max(0, int(prefetch))
        crop_options["offsets"] = offsets
        self.items, self.batch_size, self.seed, self.shuffle, self.window = items, batch_size, seed, shuffle, shuffle_buffer
        default_rank, default_size = distributed_rank_and_size()
        self.rank = default_rank if rank is None else rank
        self.world_size = default_size if world_size is None else world_size
        self.crops = HandCrops(datasets, layers=layers, **crop_options)
        self.transform = transform
        self.epoch, self.start_batch = 0, 0
        self._units, self._item_rows = self._plan_units()

    def _plan_units(self) -> tuple[list[int], np.ndarray]:
        """Items grouped by (dataset, shard, row group): their sizes, and each item's (dataset, row, side)."""
        rows_of = []
        sizes = []
        for d, ds in enumerate(self.crops.datasets):
            group_of = ds.view_row_groups()  # a view's rows (in its order) by the folder row group holding them
            if self.items == "hands":
                items = self.crops.index[self.crops.index[:, 0] == d]
            else:
                rows = np.arange(len(ds))
                items = np.stack([np.full(len(rows), d), rows, np.full(len(rows), -1)], 1)
            groups = group_of[items[:, 1]]
            for g in np.unique(groups):  # folder order of the row groups; items in view order within each
                part = items[groups == g]
                sizes.append(len(part))
                rows_of.append(part)
        return sizes, np.concatenate(rows_of) if rows_of else np.zeros((0, 3), np.int64)

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self.start_batch = epoch, 0
        self.crops.set_epoch(epoch)

    def plan(self):
        return rank_plan(epoch_order(self._units, self.seed, self.epoch, self.shuffle, self.window), self.rank,
                         self.world_size)

    def __len__(self) -> int:
        n = int(np.sum(self._units))
        return -(-n // self.world_size) if n else 0

    def state_dict(self, consumed: int) -> dict:
        """The state after this rank consumed `consumed` samples of the epoch (a StreamLoader counts them)."""
        return {"epoch": self.epoch, "consumed": int(consumed), "seed": self.seed, "world_size": self.world_size,
                "batch_size": self.batch_size, "items": self.items, "datasets": self._identity()}

    def _identity(self) -> list[dict]:
        """What the state's positions index into: each dataset's rows and its shards' checksums (a folder may move;
        its content may not change)."""
        import hashlib

        out = []
        for ds in self.crops.datasets:
            digest = hashlib.sha256("".join(s.sha256 for s in ds.metadata.shards).encode()).hexdigest()
            out.append({"rows": len(ds), "shards_sha256": digest, "layers": list(ds.layers)})
        return out

    def load_state_dict(self, state: dict) -> None:
        from handdata.io.errors import HanddataError

        if state.get("datasets") != self._identity() or state.get("items", self.items) != self.items:
            raise HanddataError(None, None, "the loader state was saved from another dataset (or another mixture, "
                                "item kind or layers): its positions would index other samples; start the epoch over")
        for key in ("seed", "world_size", "batch_size"):
            if state[key] != getattr(self, key):
                raise ValueError(f"the state was saved with {key} {state[key]}, this stream has {getattr(self, key)}")
        if state["consumed"] % self.batch_size and state["consumed"] < len(self):
            raise ValueError(f"consumed {state['consumed']} is not a whole number of batches of {self.batch_size}")
        self.epoch, self.start_batch = state["epoch"], state["consumed"] // self.batch_size
        self.crops.set_epoch(self.epoch)

    def __iter__(self):
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        plan = self.plan()
        positions = worker_positions(len(plan), self.batch_size, worker, workers, self.start_batch)
        if not self.prefetch:
            yield from (self._item(plan, int(p)) for p in positions)
            return
        from collections import deque
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=min(4, self.prefetch)) as pool:
            ahead: deque = deque()
            for position in positions:
                ahead.append(pool.submit(self._item, plan, int(position)))
                if len(ahead) > self.prefetch:
                    yield ahead.popleft().result()
            while ahead:
                yield ahead.popleft().result()

    def _item(self, plan, position: int):
        """The sample at `position` of the rank's plan (its randomness from (seed, epoch, item) alone)."""
        item = int(plan.items[position])
        d, row, side = (int(v) for v in self._item_rows[item])
        dataset = self.crops.datasets[d]
        if self.items == "hands":
            rng = np.random.default_rng([self.seed, self.epoch, item]) if self.crops.jitter else None
            if self.crops.offsets is not None:
                sample = self.crops.window(dataset, row, SIDES[side], rng)
            else:
                sample = self.crops.sample(dataset[row], SIDES[side], rng, dataset)
        else:
            transform = self.transform or _default_frames_transform()
            wants = getattr(transform, "wants_rng", False)

            def one(frame_row: dict):
                rng = np.random.default_rng([self.seed, self.epoch, item]) if wants else None
                return transform(frame_row, dataset, rng) if rng is not None else transform(frame_row, dataset)

            if self.crops.offsets is not None:
                from torch.utils.data import default_collate

                rows, pad = dataset.window_rows(row, self.crops.offsets)
                sample = default_collate([one(dataset.folder_row(int(r))) for r in rows])
                (sample if isinstance(sample, dict) else sample[-1])["is_pad"] = torch.from_numpy(pad.copy())
            else:
                sample = one(dataset[row])
        if isinstance(sample, dict):
            sample["padding"], sample["position"] = bool(plan.padding[position]), int(position)
        else:  # (inputs, targets, meta_info): the markers go with meta_info
            sample[-1]["padding"], sample[-1]["position"] = bool(plan.padding[position]), int(position)
        return sample


def _default_frames_transform():
    from handdata.loaders.wildhands import WildHandsTransform

    return WildHandsTransform(task="pose")


class StreamLoader(DataLoader):
    """A DataLoader over a FrameStream that counts the samples it yielded: `state_dict()` saves where the epoch
    is, `load_state_dict()` (before iterating) resumes there, on exactly the samples that were left."""

    def __init__(self, stream: FrameStream, **kwargs):
        kwargs.setdefault("batch_size", stream.batch_size)
        if kwargs["batch_size"] != stream.batch_size:
            raise ValueError(f"the loader's batch_size {kwargs['batch_size']} must be the stream's {stream.batch_size}")
        super().__init__(stream, **kwargs)
        self.stream, self.consumed = stream, 0

    def __iter__(self):
        self.consumed = self.stream.start_batch * self.stream.batch_size
        for batch in super().__iter__():
            self.consumed += _batch_length(batch)
            yield batch
        self.stream.start_batch = 0

    def state_dict(self) -> dict:
        return self.stream.state_dict(self.consumed)

    def load_state_dict(self, state: dict) -> None:
        self.stream.load_state_dict(state)
        self.consumed = state["consumed"]


def _batch_length(batch) -> int:
    if isinstance(batch, dict):
        return len(batch["position"])
    return len(batch[-1]["position"])
