"""Benchmark: the audit's checks (handdata.quality.audit.audit_flags) over 1,000,000 hands (500,000 rows, both
hands: 1,000 sequences of 500 frames, smooth 3D motion, pinhole cameras), against the floor of one numpy pass
over the same 3D joints (the bone lengths alone), in the same process.
Run: python benchmarks/audit.py [--rows 500000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from handdata.core.joints import SKELETON_EDGES
from handdata.quality.audit import audit_flags


def synthetic(rows: int, per_sequence: int = 500) -> tuple[dict, dict]:
    t = np.arange(rows) % per_sequence
    from handdata.samples.arctic import canonical_hand

    hand = canonical_hand("right")  # a hand's shape (mano21, metres)
    k = np.array([600.0, 600.0, 320.0, 240.0])
    out_rows = {"sample_id": np.array([f"s/{i}" for i in range(rows)], dtype=object),
                "sequence": np.array([f"seq{i // per_sequence}" for i in range(rows)], dtype=object),
                "camera": np.array(["0"] * rows, dtype=object), "frame": t.astype(np.int64),
                "size": np.tile([640, 480], (rows, 1)), "intrinsics": np.tile(k, (rows, 1)),
                "model": np.array(["pinhole"] * rows, dtype=object), "params": [None] * rows}
    hands = {}
    for side, x in (("right", 0.1), ("left", -0.1)):
        centre = np.stack([x + 0.05 * np.sin(t / 30), 0.02 * np.cos(t / 20), 0.5 + 0.05 * np.sin(t / 50)], 1)
        j3 = centre[:, None] + hand[None]
        j2 = np.stack([k[0] * j3[..., 0] / j3[..., 2] + k[2], k[1] * j3[..., 1] / j3[..., 2] + k[3]], -1)
        hands[side] = {"present": np.ones(rows, bool), "valid": np.ones((rows, 21), bool), "j2": j2, "j3": j3}
    return out_rows, hands


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=500_000)
    args = parser.parse_args()
    rows, hands = synthetic(args.rows)
    start = time.perf_counter()
    parents, children = np.array([p for p, _ in SKELETON_EDGES]), np.array([c for _, c in SKELETON_EDGES])
    for side in hands:
        np.linalg.norm(hands[side]["j3"][:, children] - hands[side]["j3"][:, parents], axis=-1)
    floor = time.perf_counter() - start
    start = time.perf_counter()
    flags, _ = audit_flags(rows, hands)
    seconds = time.perf_counter() - start
    print(f"{2 * args.rows} hands: every check in {seconds:.1f} s ({2 * args.rows / seconds:,.0f} hands/s), {len(flags)} "
          f"flags on clean data; floor (3D bone lengths alone) {floor:.2f} s; ratio {seconds / floor:.0f}x; target < 60 s")


if __name__ == "__main__":
    main()
