"""Hardening, item by item where no other module's tests cover it: paths that leave ROOT, C-library bounds, a
worker that crashes, errors naming the source file, the hidden ARCTIC test split, the CLI's unknown source."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import handdata
from handdata.io.errors import HanddataError
from handdata.converters import convert


def test_an_assemblyhands_file_name_leaving_the_root_is_an_item_error(tmp_path):
    from handdata.samples.assemblyhands import write_assemblyhands_sample

    root = tmp_path / "assembly"
    write_assemblyhands_sample(root)
    (tmp_path / "secret.jpg").write_bytes(next((root / "images").rglob("*.jpg")).read_bytes())
    path = root / "annotations/train/assemblyhands_train_ego_data_v1-1.json"
    ego = json.loads(path.read_text())
    ego["images"][0]["file_name"] = "../../secret.jpg"
    path.write_text(json.dumps(ego))
    with pytest.raises(HanddataError, match=r"ego_data_v1-1.json: image 1: path '../../secret.jpg' leaves the dataset"):
        convert("assemblyhands", root, tmp_path / "a", workers=1)
    summary = convert("assemblyhands", root, tmp_path / "b", workers=1, on_error="skip")
    assert summary.counts["frames"] == 31 and "leaves the dataset root" in summary.errors[0]["reason"]
    assert all("secret" not in (r["image"]["path"] or "") for r in handdata.open(tmp_path / "b", decode=False))


def test_an_arctic_imgname_leaving_the_root_is_refused(arctic_copy, tmp_path):
    split = arctic_copy / "splits" / "p2_train.npy"
    data = np.load(split, allow_pickle=True).item()
    data["imgnames"][0] = "./arctic_data/data/images/../../../0/00010.jpg"
    np.save(split, data)
    with pytest.raises(HanddataError, match="imgname is not <sid>/<seq>/<view>/<number>.jpg"):
        convert("arctic", arctic_copy, tmp_path / "out", workers=1)


def test_a_polygon_vertex_at_1e9_is_an_error_for_its_frame_not_a_crash(tmp_path):
    from handdata.samples.visor import write_visor_sample

    root = tmp_path / "visor"
    write_visor_sample(root, videos={"train": ["P01_01"]}, zipped=False)
    path = root / "GroundTruth-SparseAnnotations/annotations/train/P01_01.json"
    data = json.loads(path.read_text())
    data["video_annotations"][0]["annotations"][0]["segments"][0][0] = [1e9, 5.0]
    path.write_text(json.dumps(data))
    summary = convert("visor", root, tmp_path / "out", workers=1, on_error="skip")
    assert summary.counts["frames"] == len(data["video_annotations"]) - 1
    assert "polygon vertex (1e+09, 5) is far outside the 1920x1080 image" in summary.errors[0]["reason"]


CRASHING = textwrap.dedent('''
    """A converter whose second unit kills its worker with SIGSEGV (a C library crashing on its input)."""
    import os, signal
    import numpy as np
    from handdata.core.converter import Unit
    from handdata.core.frames import Frames, ImageRef
    from handdata.core.options import SourceOptions
    from dataclasses import dataclass
    from pathlib import Path

    DATASET = "crashing"
    ROOT_HELP = "a folder of JPEGs"

    @dataclass(frozen=True)
    class Options(SourceOptions):
        pass

    def units(root, options, ctx):
        return [Unit(f"u{i}", (Path(root), i)) for i in range(4)]

    def convert(unit, ctx):
        root, i = unit.payload
        if i == 1:
            os.kill(os.getpid(), signal.SIGSEGV)
        yield Frames(DATASET, "train", f"seq{i}", "0", np.array([i]), [ImageRef("a.jpg", file=root / "a.jpg")])

    import handdata.converters
    handdata.converters.CONVERTERS[DATASET] = __import__(__name__)
''')

RUNNER = textwrap.dedent('''
    import sys
    import crashing  # registers itself
    from handdata.execution import convert as run, jobs
    real = jobs.worker_context

    def with_plugin():
        mp = real()
        mp.set_forkserver_preload(["handdata.execution.preload", "crashing"])
        return mp

    jobs.worker_context = with_plugin
    summary = run.convert(crashing, sys.argv[1], sys.argv[2], workers=2, on_error=sys.argv[3])
    print(summary.counts["frames"], [e["unit"] for e in summary.errors], summary.errors[0]["reason"])
''')


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
@pytest.mark.parametrize("policy", ["skip", "fail"])
def test_a_worker_that_crashes_does_not_abort_the_run(tmp_path, policy):
    import cv2

    (tmp_path / "plugin").mkdir()
    (tmp_path / "plugin" / "crashing.py").write_text(CRASHING)
    (tmp_path / "root").mkdir()
    cv2.imwrite(str(tmp_path / "root" / "a.jpg"), np.zeros((8, 8, 3), np.uint8))
    env = dict(os.environ, PYTHONPATH=str(tmp_path / "plugin"))
    proc = subprocess.run([sys.executable, "-c", RUNNER, str(tmp_path / "root"), str(tmp_path / "out"), policy],
                          capture_output=True, text=True, env=env, timeout=120)
    if policy == "skip":
        assert proc.returncode == 0, proc.stderr
        frames, units, reason = proc.stdout.split(" ", 2)
        assert frames == "3" and units == "['u1']" and "u1" not in reason and "its worker process died" in reason
    else:
        assert proc.returncode == 1 and "u1: its worker process died" in proc.stderr


def test_a_non_finite_arctic_joint_names_the_split_file_not_scratch(arctic_copy, tmp_path):
    split = arctic_copy / "splits" / "p2_train.npy"
    data = np.load(split, allow_pickle=True).item()
    joints = data["data_dict"]["s01/box_grab_01"]["cam_coord"]["joints.right"]
    joints[:, :, 3] = np.nan  # one joint of every frame (a whole NaN array would be "no 3D": null)
    np.save(split, data)
    summary = convert("arctic", arctic_copy, tmp_path / "out", workers=1, on_error="skip")
    files = {e["file"] for e in summary.errors}
    assert files == {str(split)} and all("_work" not in json.dumps(e) for e in summary.errors)
    assert "right hand: joints marked valid are not finite" in summary.errors[0]["reason"]


def test_the_arctic_test_split_is_refused_up_front(arctic_sample, tmp_path, cli):
    result = cli("convert", "arctic", arctic_sample.root, tmp_path / "out", "--split", "test")
    assert result.exit_code == 2 and "ARCTIC keeps its test ground truth hidden" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "out" / "_work").exists()


def test_an_unknown_source_gets_the_registry_message(cli, tmp_path):
    result = cli("convert", "arktik", tmp_path, tmp_path / "out")
    assert result.exit_code == 2
    assert "unknown source 'arktik'; known sources: arctic, assemblyhands, visor, ego4d" in result.output
