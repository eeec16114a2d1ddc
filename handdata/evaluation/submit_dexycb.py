"""DexYCB's HPE result file, written from joint predictions, and its check.

A text file, one line per sample, 64 comma-separated numbers: the toolkit's sample index, then the 21 joints x, y,
z in mm, camera frame, the toolkit's joint order (dex-ycb-toolkit@64551b0 README.md:392-395; read by
hpe_eval.py:116-130, which asserts a line for every labelled sample, :161). The index is the row's meta
`dexycb_index`; lines in index order.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from handdata.core.joints import MANO21_TO_DEXYCB21
from handdata.core.schema import SIDES
from handdata.evaluation.inputs import batches
from handdata.evaluation.submit import SubmitSummary, WriteChecked, units_problem
from handdata.io.errors import HanddataError

MM = 1000.0


def _labelled(hand, i: int) -> bool:
    return bool(hand.present[i] and hand.joints_valid[i].all() and np.isfinite(hand.joints_3d[i]).all())


def write(dataset, predictions, out: Path, write_checked: WriteChecked, offset: bool = False) -> SubmitSummary:
    """One line per hand predicted; refuses predictions that leave a labelled sample out (the scorer asserts)."""
    from handdata.evaluation.submit import open_joints_3d

    data, pred = open_joints_3d(dataset, predictions, "dexycb")
    try:
        lines, labelled = _lines(data, pred)
    finally:
        pred.close()
    write_checked("".join(f"{lines[k]}\n" for k in sorted(lines)).encode())
    return SubmitSummary("dexycb", out, len(lines), len(lines), [f"{labelled} labelled samples; score with the "
                                                                 "toolkit's examples/evaluate_hpe.py --res_file"])


def _lines(data, pred) -> tuple[dict[int, str], int]:
    lines: dict[int, str] = {}
    labelled = 0
    for batch in batches(data, pred, fields={"joints_3d", "joints_valid", "meta"}):
        for i in range(len(batch)):
            index = batch.meta_of(i).get("dexycb_index")
            if not isinstance(index, int):
                raise HanddataError(data.path, batch.sample_id[i], "no dexycb_index in meta: not a DexYCB dataset "
                                    "converted by handdata")
            for side in SIDES:
                hand, joints = batch.hands[side], batch.pred[(side, "3d")][i]
                needed = _labelled(hand, i)
                labelled += needed
                if not np.isfinite(joints).all():
                    if needed:
                        raise HanddataError(pred.source, f"{batch.sample_id[i]} {side} hand", "no prediction: the "
                                            "toolkit asserts a line for every labelled sample (hpe_eval.py:161)")
                    continue
                if hand.present[i] or needed:
                    mm = joints[MANO21_TO_DEXYCB21].astype(np.float64) * MM  # metres -> mm, mano21 -> the toolkit's order
                    lines[index] = ",".join([str(index)] + [repr(float(v)) for v in mm.reshape(-1)])
    return lines, labelled


def check(file: Path, dataset=None, offset: bool | None = None) -> tuple[list[str], list[str]]:
    problems, seen, hands = [], {}, []
    try:
        text = file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise HanddataError(file, None, f"unreadable ({exc})") from None
    for number, line in enumerate(text.splitlines(), start=1):
        parts = line.split(",")
        if len(parts) != 64:  # hpe_eval.py:123-126 raises
            problems.append(f"line {number}: {len(parts)} comma-separated numbers, the scorer reads 64")
            continue
        try:
            index, values = int(parts[0]), np.array(parts[1:], np.float64).reshape(21, 3)
        except ValueError:
            problems.append(f"line {number}: not an index and 63 numbers")
            continue
        if index in seen:
            problems.append(f"line {number}: index {index} again (line {seen[index]}): the scorer keeps the last")
        seen[index] = number
        if not np.isfinite(values).all():
            problems.append(f"line {number}: not finite")
        else:
            hands.append(values)
    problems += units_problem(hands, MM, "millimetres")
    facts = [f"{len(seen)} samples"]
    if dataset is not None:
        table = dataset.to_table(columns=["meta"] + [f"{s}_{c}" for s in SIDES for c in ("valid", "joints_valid")])
        labelled = np.zeros(table.num_rows, bool)
        for side in SIDES:  # a DexYCB hand is labelled whole: valid, with its 21 joints
            joints_valid = np.array(table.column(f"{side}_joints_valid").to_pylist(), bool).reshape(-1, 21)
            labelled |= np.array(table.column(f"{side}_valid").to_pylist(), bool) & joints_valid.all(1)
        metas = table.column("meta").to_pylist()
        needed = [json.loads(metas[i])["dexycb_index"] for i in np.flatnonzero(labelled)]
        missing = sorted(set(needed) - set(seen))
        if missing:
            problems.append(f"{len(missing)} labelled samples have no line (the first: index {missing[0]}); the "
                            "scorer asserts every one (hpe_eval.py:161)")
        facts.append(f"coverage checked against {dataset.path}: {len(needed)} labelled samples")
    return problems, facts
