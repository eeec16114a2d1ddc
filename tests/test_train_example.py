"""examples/train_minimal.py feeds a real training loop: 2 DataLoader workers, a weighted mix of three sources."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

import handdata
from handdata.labels.hands23 import label_hands23
from handdata.samples.arctic import write_arctic_sample
from handdata.samples.assemblyhands import write_assemblyhands_sample
from handdata.samples.hands23 import write_hands23_result
from handdata.samples.visor import write_visor_sample

pytest.importorskip("torch")
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "train_minimal.py"


@pytest.mark.slow
def test_the_minimal_training_loop_learns(tmp_path):
    write_arctic_sample(tmp_path / "a", num_frames=30, protocols=("p2",), image_sets=("cropped",), texture=True)
    handdata.convert("arctic", tmp_path / "a", tmp_path / "arctic", workers=1)
    write_assemblyhands_sample(tmp_path / "ah")
    handdata.convert("assemblyhands", tmp_path / "ah", tmp_path / "assembly", workers=1)
    write_visor_sample(tmp_path / "v", zipped=False)
    handdata.convert("visor", tmp_path / "v", tmp_path / "visor", workers=1)
    label_hands23(tmp_path / "visor", write_hands23_result(tmp_path / "visor", tmp_path / "det").result)
    spec = importlib.util.spec_from_file_location("train_minimal", EXAMPLE)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    history = example.train([str(tmp_path / d) for d in ("arctic", "assembly", "visor")], [2, 1, 1], steps=40,
                            workers=2)  # every batch passes check_batch, or this raises
    assert len(history) == 40
    first, last = sum(history[:5]) / 5, sum(history[-5:]) / 5
    assert last < 0.75 * first, (first, last)
