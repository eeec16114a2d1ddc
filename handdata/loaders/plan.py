"""Which samples a rank and a worker read in an epoch, exactly once each, resumable: the streaming loader's plan.

The unit of work is a (file, row group) of a dataset, holding the items (frames or hands) of its rows. For an
epoch e, with seed s:
1. the units are permuted (a generator seeded by (s, e)), their items concatenated, and the sequence shuffled
   within consecutive windows of `window` items (each window by its own seed): a shuffle buffer of that size
   whose outcome depends on nothing but (s, e), so a resumed epoch replays it exactly;
2. ranks get equal counts (DDP steps in lockstep): the sequence is padded to a multiple of the world size with
   its own first items, marked as padding, and rank r takes the r-th contiguous part (contiguous: a rank reads
   its own row groups);
3. within a rank the sequence is cut into batches, and worker w of W yields batches w, w + W, ... in order:
   PyTorch's DataLoader takes batches from its workers in turn, so the rank sees its sequence in plan order
   whatever W is; a resume after k batches gives batch k to worker 0 (where the loader's turns start again).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def epoch_order(unit_sizes: list[int], seed: int, epoch: int, shuffle: bool = True, window: int = 1024) -> np.ndarray:
    """All item ids (items numbered unit by unit) in epoch order."""
    starts = np.concatenate([[0], np.cumsum(unit_sizes)]).astype(np.int64)
    units = np.arange(len(unit_sizes))
    if shuffle:
        units = np.random.default_rng([seed, epoch]).permutation(len(unit_sizes))
    order = np.concatenate([np.arange(starts[u], starts[u + 1]) for u in units]) if len(units) else np.zeros(0, np.int64)
    if shuffle and window > 1:
        for w, start in enumerate(range(0, len(order), window)):
            part = order[start : start + window]
            order[start : start + window] = part[np.random.default_rng([seed, epoch, w, 1]).permutation(len(part))]
    return order


@dataclass(frozen=True)
class RankPlan:
    items: np.ndarray  # (n,) item ids, in the order the rank sees them
    padding: np.ndarray  # (n,) bool: a repeated item, there to give every rank the same count

    def __len__(self) -> int:
        return len(self.items)


def rank_plan(order: np.ndarray, rank: int, world_size: int) -> RankPlan:
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} of a world of {world_size}")
    n = len(order)
    per_rank = -(-n // world_size) if n else 0
    extra = per_rank * world_size - n
    repeats = np.resize(order, extra) if n else np.zeros(0, np.int64)  # the first items again (cycling if needed)
    padded = np.concatenate([order, repeats])
    padding = np.concatenate([np.zeros(n, bool), np.ones(extra, bool)])
    part = slice(rank * per_rank, (rank + 1) * per_rank)
    return RankPlan(padded[part], padding[part])


def worker_positions(n: int, batch_size: int, worker: int, num_workers: int, start_batch: int = 0) -> np.ndarray:
    """Positions (into the rank's sequence of n) that worker `worker` yields: its batches, from `start_batch`.
    A DataLoader starts its turns at worker 0 on every iteration, so batch `start_batch` is worker 0's."""
    batches = np.arange(start_batch, -(-n // batch_size))
    mine = batches[(batches - start_batch) % num_workers == worker]
    if not len(mine):
        return np.zeros(0, np.int64)
    return np.concatenate([np.arange(b * batch_size, min((b + 1) * batch_size, n)) for b in mine])
