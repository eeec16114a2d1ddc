"""Every option of every command reaches the library call it makes: each command is run with a non-default value
for each of its options, the library function it calls is replaced by one that records its arguments, and the
record must hold every value. The list of options is read from the CLI itself, so a new option without a check
here fails `test_every_option_is_checked`."""

from __future__ import annotations

import dataclasses
import typing
from enum import Enum
from pathlib import Path

import pytest
import typer
import typer.main

from handdata.cli.app import app
from handdata.converters import CONVERTERS
from handdata.core.options import Executor, RunOptions, field_type, flag_name
from handdata.core.options import ImageMode, OnError

CHECKED: dict[str, set[str]] = {}  # command -> the parameters a test below gave a non-default value


def _record(monkeypatch, module, name: str) -> dict:
    """Replace `module.name` with a function that records its arguments, then ends the command (exit 0)."""
    seen: dict = {}

    def fake(*args, **kwargs):
        seen.update(args=args, kwargs=kwargs)
        raise typer.Exit(0)

    monkeypatch.setattr(module, name, fake)
    return seen


def _commands() -> dict[str, list[str]]:
    """'label hands23' -> its parameter names, for every command of the CLI."""
    root = typer.main.get_command(app)
    ctx = typer.main.click.Context(root) if hasattr(typer.main, "click") else None
    out = {}

    def walk(command, prefix, parent):
        lister = getattr(command, "list_commands", None)
        if lister is not None:
            from typer._click import Context

            ctx = Context(command, parent=parent)
            for name in lister(ctx):
                walk(command.get_command(ctx, name), f"{prefix} {name}".strip(), ctx)
        else:
            out[prefix] = [p.name for p in command.params]

    del ctx
    walk(root, "", None)
    return out


RUN_FLAGS = ["--workers", "3", "--executor", "ray", "--ray-address", "head:6379"]
RUN_VALUES = {"workers": 3, "executor": Executor.ray, "ray_address": "head:6379"}


def _other_value(cls, field: dataclasses.Field, tmp_path: Path):
    """(argv for the field, the value the Options must then hold): anything but its default."""
    typ, _ = field_type(cls, field)
    flag = flag_name(field)
    if isinstance(typ, type) and issubclass(typ, Enum):
        member = next(m for m in typ if m != field.default)
        return [flag, member.value], member
    if typ is bool:
        return [flag], True
    if typ is Path:
        return [flag, str(tmp_path / field.name)], tmp_path / field.name
    if typing.get_origin(typ) is tuple:
        return [flag, "a", flag, "b"], ("a", "b")
    if typ is int:
        value = (field.default if field.default is not None else 0) + 2
        return [flag, str(value)], value
    if typ is float:
        value = round((field.default or 0.0) / 2 + 0.05, 3)
        return [flag, str(value)], value
    return [flag, "x1"], "x1"


@pytest.mark.parametrize("source", sorted(CONVERTERS))
def test_convert_passes_every_source_and_run_option(source, cli, monkeypatch, tmp_path):
    import handdata.converters as convert_module

    module = CONVERTERS[source]
    argv, values = [], {}
    for field in dataclasses.fields(module.Options):
        args, value = _other_value(module.Options, field, tmp_path)
        argv += args
        values[field.name] = value
    seen = _record(monkeypatch, convert_module, "convert")
    result = cli("convert", source, tmp_path / "root", tmp_path / "out", *argv, *RUN_FLAGS, "--on-error", "skip",
                 "--images", "reference", "--overwrite", "--limit", "2")
    assert result.exit_code == 0, result.output
    got_source, root, out, options, run = seen["args"]
    assert (got_source, root, out) == (source, tmp_path / "root", str(tmp_path / "out"))  # OUT: a folder or a URI
    assert options == module.Options(**values)
    assert run == RunOptions(**RUN_VALUES, on_error=OnError.skip, images=ImageMode.reference, overwrite=True,
                             limit=2, progress=True)
    CHECKED[f"convert {source}"] = {"root", "out", *values, *RUN_VALUES, "on_error", "images", "overwrite", "limit"}


def test_label_commands(cli, monkeypatch, tmp_path):
    import handdata.labels.hands23 as hands23
    import handdata.labels.wildhands as wildhands

    seen = _record(monkeypatch, hands23, "label_hands23")
    result = cli("label", "hands23", tmp_path / "d", "--detections", tmp_path / "r.json", "--masks", tmp_path / "m",
                 "--name", "h2", "--min-iou", "0.7", "--on-error", "skip", *RUN_FLAGS)
    assert result.exit_code == 0, result.output
    assert seen["args"] == (str(tmp_path / "d"), tmp_path / "r.json", tmp_path / "m")  # a folder or a URI
    assert seen["kwargs"] == {"name": "h2", "min_iou": 0.7,
                              "run": RunOptions(**RUN_VALUES, on_error=OnError.skip, progress=True)}
    CHECKED["label hands23"] = {"dataset", "detections", "masks", "name", "min_iou", "on_error", *RUN_VALUES}

    seen = _record(monkeypatch, wildhands, "label_wildhands")
    result = cli("label", "wildhands", tmp_path / "d", "--grasp", tmp_path / "g.pkl", "--masks", tmp_path / "m.npz",
                 "--modal", tmp_path / "modal.pkl", "--name", "w2", "--on-error", "skip", *RUN_FLAGS)
    assert result.exit_code == 0, result.output
    assert seen["args"] == (str(tmp_path / "d"), tmp_path / "g.pkl", tmp_path / "m.npz")
    assert seen["kwargs"] == {"name": "w2", "modal": tmp_path / "modal.pkl",
                              "run": RunOptions(**RUN_VALUES, on_error=OnError.skip, progress=True)}
    CHECKED["label wildhands"] = {"dataset", "grasp", "masks", "modal", "name", "on_error", *RUN_VALUES}


def test_epichands_commands(cli, monkeypatch, tmp_path):
    import handdata.quality.epichands_audit as audit
    import handdata.quality.epichands_testset as testset

    seen = _record(monkeypatch, testset, "build")
    result = cli("epichands", "build", tmp_path / "out", "--keypoints", tmp_path / "k.pkl", "--visor", tmp_path / "v",
                 "--detections", tmp_path / "r.json", "--min-visible", "5", "--min-iou", "0.4", "--correct",
                 tmp_path / "c.json", "--on-error", "skip", "--overwrite", *RUN_FLAGS)
    assert result.exit_code == 0, result.output
    assert seen["args"] == (tmp_path / "out", tmp_path / "k.pkl", tmp_path / "v", tmp_path / "r.json", 5, 0.4,
                            tmp_path / "c.json", RunOptions(**RUN_VALUES, on_error=OnError.skip, overwrite=True,
                                                            progress=True))
    CHECKED["epichands build"] = {"out", "keypoints", "visor_root", "detections", "min_visible", "min_iou", "correct",
                                  "on_error", "overwrite", *RUN_VALUES}

    seen = _record(monkeypatch, audit, "audit_dataset")
    result = cli("epichands", "audit", tmp_path / "d", "--report", tmp_path / "rep", "--min-visible", "6")
    assert result.exit_code == 0, result.output
    assert seen["args"] == (tmp_path / "d", tmp_path / "rep") and seen["kwargs"] == {"min_visible": 6}
    CHECKED["epichands audit"] = {"dataset", "report", "min_visible"}


def test_evaluation_commands(cli, monkeypatch, tmp_path):
    import handdata.evaluation as evaluation
    import handdata.evaluation.overlap as overlap
    import handdata.evaluation.submit as submit

    seen = _record(monkeypatch, evaluation, "evaluate")
    result = cli("eval", tmp_path / "d", tmp_path / "p.parquet", "--protocol", "wildhands", "--by", "camera",
                 "--json", tmp_path / "r.json", "--exclude-flags", "side_swap", "--exclude-flags", "frame_offset",
                 "--workers", "3")
    assert result.exit_code == 0, result.output
    assert seen["args"] == (tmp_path / "d", tmp_path / "p.parquet")
    assert seen["kwargs"] == {"protocol": "wildhands", "by": "camera", "exclude_flags": ["side_swap", "frame_offset"],
                              "run": RunOptions(workers=3)}
    CHECKED["eval"] = {"dataset", "predictions", "protocol", "by", "json_path", "exclude_flags",
                       "workers"}  # --json: the CLI writes the report

    seen = _record(monkeypatch, submit, "submit")
    result = cli("submit", "egoexo4d", tmp_path / "d", tmp_path / "p.parquet", "--out", tmp_path / "s.json",
                 "--offset")
    assert result.exit_code == 0, result.output
    assert seen["args"] == ("egoexo4d", tmp_path / "d", tmp_path / "p.parquet", tmp_path / "s.json")
    assert seen["kwargs"] == {"offset": True}
    seen = _record(monkeypatch, submit, "check")
    result = cli("submit", "--check", tmp_path / "s.json", "egoexo4d", tmp_path / "d", "--offset")
    assert result.exit_code == 0, result.output
    assert seen["args"] == (tmp_path / "s.json", "egoexo4d", tmp_path / "d", True)
    CHECKED["submit"] = {"benchmark", "dataset", "predictions", "out", "offset", "check_file"}

    seen = _record(monkeypatch, overlap, "overlap")
    result = cli("overlap", tmp_path / "a", tmp_path / "b", "--against", tmp_path / "c", "--out", tmp_path / "o.parquet",
                 "--max-hamming", "2", *RUN_FLAGS)
    assert result.exit_code == 0, result.output
    assert seen["args"] == ([str(tmp_path / "a"), str(tmp_path / "b")], [str(tmp_path / "c")])
    assert seen["kwargs"] == {"out": tmp_path / "o.parquet", "max_hamming": 2,
                              "run": RunOptions(**RUN_VALUES, progress=True)}
    CHECKED["overlap"] = {"items", "out", "max_hamming", *RUN_VALUES}


def test_dataset_commands(cli, monkeypatch, tmp_path):
    import handdata.quality.validate as validate
    import handdata.tools.demo as demo
    import handdata.tools.export as export

    seen = _record(monkeypatch, validate, "validate")
    assert cli("validate", tmp_path / "d", *RUN_FLAGS, "--root", tmp_path / "moved", "--source",
               tmp_path / "src").exit_code == 0
    assert seen["args"] == (tmp_path / "d", RunOptions(**RUN_VALUES, progress=True))
    assert seen["kwargs"] == {"root": tmp_path / "moved", "source": tmp_path / "src"}
    CHECKED["validate"] = {"dataset", "root", "source", *RUN_VALUES}
    seen = _record(monkeypatch, validate, "info")
    assert cli("info", tmp_path / "d", "--json").exit_code == 0 and seen["args"] == (tmp_path / "d",)
    CHECKED["info"] = {"dataset", "as_json"}
    seen = _record(monkeypatch, export, "export_images")
    assert cli("export-images", tmp_path / "d", tmp_path / "imgs").exit_code == 0
    assert seen["args"] == (tmp_path / "d", tmp_path / "imgs")
    CHECKED["export-images"] = {"dataset", "directory"}
    seen = _record(monkeypatch, demo, "run_demo")
    assert cli("demo", tmp_path / "demo", "--workers", "3").exit_code == 0
    assert seen["args"] == (tmp_path / "demo",) and seen["kwargs"] == {"workers": 3, "progress": False}
    CHECKED["demo"] = {"directory", "workers"}
    import handdata.tools.preview as preview

    seen = _record(monkeypatch, preview, "preview")
    assert cli("preview", tmp_path / "d", "--out", tmp_path / "p.png", "--n", "5", "--layers", "hands23",
               "--layers", "wildhands").exit_code == 0
    assert seen["args"] == (tmp_path / "d", tmp_path / "p.png")
    assert seen["kwargs"] == {"n": 5, "layers": ["hands23", "wildhands"]}
    CHECKED["preview"] = {"dataset", "out", "n", "layers"}
    import handdata.quality.verify as verify

    seen = _record(monkeypatch, verify, "verify")
    assert cli("verify", "arctic", tmp_path / "dl", "--checksums", tmp_path / "c.json", "--workers", "3").exit_code == 0
    assert seen["args"] == ("arctic", tmp_path / "dl", tmp_path / "c.json")
    assert seen["kwargs"] == {"workers": 3, "progress": True}
    CHECKED["verify"] = {"source", "downloads", "checksums", "workers"}
    import handdata.quality.audit as audit_module

    seen = _record(monkeypatch, audit_module, "audit")
    assert cli("audit", tmp_path / "d", "--report", tmp_path / "r", "--no-layer", *RUN_FLAGS).exit_code == 0
    assert seen["args"] == (tmp_path / "d", tmp_path / "r")
    assert seen["kwargs"] == {"layer": False, "run": RunOptions(**RUN_VALUES, progress=True)}
    CHECKED["audit"] = {"dataset", "report", "layer", *RUN_VALUES}


def test_export_commands(cli, monkeypatch, tmp_path):
    import handdata.tools.hamer as hamer

    seen = _record(monkeypatch, hamer, "export_hamer")
    result = cli("export", "hamer", tmp_path / "a", tmp_path / "b", "--out", tmp_path / "o", "--name", "x-1",
                 "--name", "y-2", "--shard-size", "7", "--mano-dir", tmp_path / "mano", "--box-scale", "1.5",
                 "--mix", "wilor", "--weight", "0.2", "--limit", "9")
    assert result.exit_code == 0, result.output
    assert seen["args"] == ([tmp_path / "a", tmp_path / "b"], tmp_path / "o")
    assert seen["kwargs"] == {"names": ["x-1", "y-2"], "shard_size": 7, "mano_dir": tmp_path / "mano",
                              "box_scale": 1.5, "mix": "wilor", "weight": 0.2, "limit": 9}
    CHECKED["export hamer"] = {"datasets", "out", "name", "shard_size", "mano_dir", "box_scale", "mix", "weight",
                               "limit"}


def test_every_option_is_checked():
    """Runs after the tests above (pytest keeps the file's order)."""
    missing = {name: sorted(set(params) - CHECKED.get(name, set())) for name, params in _commands().items()}
    missing = {name: params for name, params in missing.items() if params}
    assert not missing, f"options no test gives a value: {missing}"
