"""The `handdata` command (DESIGN.md §3): each command parses options, calls one library function, prints.

Exit codes: 0 done; 1 done, but items were skipped under --on-error skip; 2 bad input or usage (one line naming
the file and what was wrong); 3 an internal error (a bug: rerun with --debug for the traceback); 130 interrupted
(Ctrl-C: one line). `--debug` and `--verbose` go before or after the command; a stdout its reader closed
(`handdata demo | head -1`) ends the command quietly, exit 0.

Start-up: every command, and `--help`, first imports this module, so it imports only typer and light modules
(options, errors, the converter registry's names); each command imports the library it calls in its body, and a
source's `convert` command is built from its converter when that source runs (tests/test_cli_startup.py).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import logging
import os
import sys
import typing
from pathlib import Path
from typing import Annotated, Callable, List, Optional

import typer
import typer.core
import typer.main

from handdata.converters import SUMMARIES
from handdata.io.errors import HanddataError
from handdata.core.options import OnError
from handdata.core.options import RunOptions, field_type, flag_name
from handdata.dataset.layout import location

class _OneLineErrors(typer.core.TyperGroup):
    """Usage errors (an unknown option, a bad value) as one line on stderr, exit 2, like every other bad input."""

    def main(self, *args, standalone_mode: bool = True, **kwargs):
        from typer import Abort
        from typer._click.exceptions import ClickException, NoArgsIsHelpError  # typer >= 0.26 (its own click)

        try:
            code = super().main(*args, standalone_mode=False, **kwargs)
        except NoArgsIsHelpError as exc:  # no arguments: the help, as typer shows it
            if not standalone_mode:
                raise
            exc.show()
            sys.exit(exc.exit_code)
        except ClickException as exc:
            if not standalone_mode:
                raise
            where = exc.ctx.command_path if getattr(exc, "ctx", None) is not None else "handdata"
            typer.echo(f"error: {' '.join(exc.format_message().split())} (see {where} --help)", err=True)
            sys.exit(exc.exit_code)
        except Abort:
            if not standalone_mode:
                raise
            typer.echo("aborted", err=True)
            sys.exit(1)
        if code == 130:  # typer's exit code for a KeyboardInterrupt anywhere in the command (it prints nothing)
            from handdata.cli.interrupt import interrupted

            interrupted()
        if standalone_mode:
            sys.exit(code if isinstance(code, int) else 0)
        return code


app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False, cls=_OneLineErrors,
                  help="Egocentric hand-pose datasets as one kind of Parquet shard.")

_state = {"debug": False}


def _version(value: bool) -> None:
    if value:
        from handdata import __version__

        typer.echo(f"handdata {__version__}")
        raise typer.Exit(0)


@app.callback()
def _main(debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks.")] = False,
          verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log progress details.")] = False,
          version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                                help="Print the version and exit.")] = False) -> None:
    _state["debug"] = debug
    logging.basicConfig(level=logging.DEBUG if debug else logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


def _handles_errors(command: Callable) -> Callable:
    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except HanddataError as exc:
            if _state["debug"]:
                raise
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None
        except (typer.Exit, typer.Abort, KeyboardInterrupt):
            raise

        except Exception as exc:
            if _state["debug"]:
                raise
            typer.echo(f"internal error ({type(exc).__name__}: {exc}); this is a bug: rerun with --debug and "
                       "report the traceback", err=True)
            raise typer.Exit(3) from None

    return wrapper


# ------------------------------------------------------------------------------------------------ convert

def _run_flag(name: str):
    """The typer annotation of RunOptions field `name`: its flag, help and bounds, from the field itself."""
    field = next(f for f in dataclasses.fields(RunOptions) if f.name == name)
    typ, optional = field_type(RunOptions, field)
    extra = {} if field.metadata.get("min") is None else {"min": field.metadata["min"]}
    info = typer.Option(flag_name(field), help=field.metadata.get("help", ""), **extra)
    return Annotated[Optional[typ] if optional else typ, info], field.default


RUN_OPTIONS = {f.name: _run_flag(f.name) for f in dataclasses.fields(RunOptions) if f.metadata.get("cli", True)}
EXECUTION = ("workers", "executor", "ray_address")  # how a stage runs its jobs: every parallel stage takes them
Workers, Executor, RayAddress = (RUN_OPTIONS[k][0] for k in EXECUTION)


class _SourceGroup(typer.core.TyperGroup):
    """`handdata convert SOURCE`: one command per registered source, built from its converter's Options when that
    source is first asked for, so that `handdata --help` and `handdata convert --help` (names and summaries, from
    the registry) import no converter. An unknown SOURCE gets the registry's message (the known sources)."""

    _listing = False  # formatting this group's help: the commands' names and summaries are enough

    def list_commands(self, ctx) -> list[str]:
        return list(SUMMARIES)

    def get_command(self, ctx, name: str):
        if name not in SUMMARIES:
            return None
        if self._listing:
            return typer.core.TyperCommand(name, help=SUMMARIES[name])
        if name not in self.commands:
            from handdata.converters import get

            self.commands[name] = _click_command(_convert_command(name, get(name)), name)
        return self.commands[name]

    def format_help(self, ctx, formatter) -> None:
        self._listing = True
        try:
            super().format_help(ctx, formatter)
        finally:
            self._listing = False

    def resolve_command(self, ctx, args):
        if args and args[0] not in SUMMARIES and not args[0].startswith("-"):
            from handdata.converters import get

            try:
                get(args[0])
            except HanddataError as exc:
                ctx.fail(str(exc))
        return super().resolve_command(ctx, args)


def _click_command(function: Callable, name: str):
    """The click command typer makes of `function` (as `app.command(name)` would)."""
    single = typer.Typer(add_completion=False)
    single.command(name)(function)
    return typer.main.get_command(single)


convert_app = typer.Typer(no_args_is_help=True, cls=_SourceGroup, help="Convert a source dataset into handdata "
                          "shards.")
app.add_typer(convert_app, name="convert")


def _option_parameter(options_cls: type, field: dataclasses.Field) -> inspect.Parameter:
    """A typer option for one field of a converter's Options (its type, default, help and bounds)."""
    typ, optional = field_type(options_cls, field)
    extra = {} if field.metadata.get("min") is None else {"min": field.metadata["min"]}
    default = field.default
    if typing.get_origin(typ) is tuple:  # a repeatable option
        typ, default, optional = List[str], None, True
    annotation = Optional[typ] if optional else typ
    info = typer.Option(flag_name(field), help=field.metadata.get("help", ""), **extra)
    return inspect.Parameter(field.name, inspect.Parameter.KEYWORD_ONLY, default=default,
                             annotation=Annotated[annotation, info])


def _convert_command(name: str, module) -> Callable:
    """The `handdata convert NAME ROOT OUT` command, made from the converter's Options."""
    fields = dataclasses.fields(module.Options)
    repeatable = {f.name for f in fields if typing.get_origin(field_type(module.Options, f)[0]) is tuple}

    def command(root: Path, out: str, **values) -> None:
        run_values = {key: values.pop(key) for key in RUN_OPTIONS}
        values.update({key: tuple(values[key] or ()) for key in repeatable})  # typer gives a list or None
        _convert(name, root, out, module.Options(**values), **run_values)

    parameters = [
        inspect.Parameter("root", inspect.Parameter.POSITIONAL_OR_KEYWORD,
                          annotation=Annotated[Path, typer.Argument(help=module.ROOT_HELP)]),
        inspect.Parameter("out", inspect.Parameter.POSITIONAL_OR_KEYWORD,  # a string: a URI is not a path
                          annotation=Annotated[str, typer.Argument(help="Output dataset folder, or a pyarrow.fs "
                                                                        "URI (s3://bucket/prefix, gs://...).")]),
        *(_option_parameter(module.Options, f) for f in fields),
        *(inspect.Parameter(key, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=annotation)
          for key, (annotation, default) in RUN_OPTIONS.items()),
    ]
    command.__signature__ = inspect.Signature(parameters)
    command.__doc__ = SUMMARIES[name]
    return _handles_errors(command)


def _convert(source: str, root: Path, out: str, options, **run_values) -> None:
    from handdata.converters import convert

    summary = convert(source, root, out, options, RunOptions(**run_values, progress=True))
    manifest = summary.manifest
    counts = manifest.counts
    typer.echo(f"{source}: {counts.frames} frames in {len(manifest.shards)} shards ({manifest.total_bytes / 1e6:.1f} MB) "
               f"at {out}; units: {summary.converted} converted, {summary.resumed} already done")
    hands = ", ".join(f"{side} {c.valid} valid / {c.with_3d} 3D / {c.with_mask} mask"
                      for side, c in (("right", counts.right), ("left", counts.left)))
    typer.echo(f"hands: {hands}")
    if counts.skipped:
        typer.echo("skipped: " + ", ".join(f"{k} {v}" for k, v in counts.skipped.items()))
    if summary.errors:
        for error in summary.errors[:10]:
            typer.echo("skipped item: " + str(HanddataError(error["file"], error["item"], error["reason"])), err=True)
        if len(summary.errors) > 10:
            typer.echo(f"... and {len(summary.errors) - 10} more (manifest.json 'errors')", err=True)
        raise typer.Exit(1)



label_app = typer.Typer(no_args_is_help=True, help="Add a label layer (pseudo-labels) to a dataset.")
app.add_typer(label_app, name="label")
Dataset = Annotated[Path, typer.Argument(help="A handdata dataset folder.")]
DatasetOrUri = Annotated[str, typer.Argument(help="A handdata dataset folder, or the pyarrow.fs URI it was written to.")]
LabelOnError = RUN_OPTIONS["on_error"][0]


def _print_layer(summary) -> None:
    counts = summary.counts
    sides = ", ".join(f"{s}: {counts.get(f'{s}_matched', counts.get(f'{s}_labels', 0))} labelled"
                      for s in ("right", "left"))
    typer.echo(f"layer {summary.name} of {summary.dataset}: {sides}; " + ", ".join(
        f"{k} {v}" for k, v in counts.items() if not isinstance(v, list) and not k.startswith(("right", "left"))))
    if summary.errors:
        for error in summary.errors[:10]:
            typer.echo("skipped item: " + str(HanddataError(error["file"], error["item"], error["reason"])), err=True)
        raise typer.Exit(1)


@label_app.command("hands23")
@_handles_errors
def label_hands23_command(
    dataset: DatasetOrUri,
    detections: Annotated[Path, typer.Option("--detections", help="The Hands23 detector's result.json.")],
    masks: Annotated[Optional[Path], typer.Option("--masks", help="Its masks folder (default: masks/ beside result.json).")] = None,
    name: Annotated[str, typer.Option("--name", help="The layer's name.")] = "hands23",
    min_iou: Annotated[float, typer.Option("--min-iou", help="Box IoU a detection needs with a ground-truth hand.")] = 0.5,
    on_error: LabelOnError = OnError.fail,
    workers: Workers = None,
    executor: Executor = RUN_OPTIONS["executor"][1],
    ray_address: RayAddress = None,
) -> None:
    """Hands23 detections (grasp, hand box and mask, contact) as a label layer, matched to each row's hands."""
    from handdata.labels.hands23 import label_hands23

    run = RunOptions(on_error=on_error, workers=workers, executor=executor, ray_address=ray_address, progress=True)
    _print_layer(label_hands23(dataset, detections, masks, name=name, min_iou=min_iou, run=run))


@label_app.command("wildhands")
@_handles_errors
def label_wildhands_command(
    dataset: DatasetOrUri,
    grasp: Annotated[Path, typer.Option("--grasp", help="grasp_visor_train.pkl or grasp_ego.pkl (WildHands).")],
    masks: Annotated[Optional[Path], typer.Option("--masks", help="visor_pred_masks_train.npz or ego_blur_pred_masks.npz.")] = None,
    modal: Annotated[Optional[Path], typer.Option("--modal", help="modal_amodal_annot.pkl (VISOR: which hands are "
                                                  "unoccluded; WildHands trains masks on those only).")] = None,
    name: Annotated[str, typer.Option("--name", help="The layer's name.")] = "wildhands",
    on_error: LabelOnError = OnError.fail,
    workers: Workers = None,
    executor: Executor = RUN_OPTIONS["executor"][1],
    ray_address: RayAddress = None,
) -> None:
    """WildHands' released grasp labels, hand boxes and masks as a label layer."""
    from handdata.labels.wildhands import label_wildhands

    run = RunOptions(on_error=on_error, workers=workers, executor=executor, ray_address=ray_address, progress=True)
    _print_layer(label_wildhands(dataset, grasp, masks, name=name, modal=modal, run=run))


epichands_app = typer.Typer(no_args_is_help=True, help="Build and audit EpicHands, the 2D keypoint test set.")
app.add_typer(epichands_app, name="epichands")


@epichands_app.command("build")
@_handles_errors
def epichands_build_command(
    out: Annotated[Path, typer.Argument(help="Output dataset folder.")],
    keypoints: Annotated[Path, typer.Option("--keypoints", help="WildHands' hands_5000.pkl.")],
    visor_root: Annotated[Path, typer.Option("--visor", help="VISOR's root (GroundTruth-SparseAnnotations/ inside).")],
    detections: Annotated[Optional[Path], typer.Option("--detections", help="Hands23 result.json on those frames.")] = None,
    min_visible: Annotated[int, typer.Option("--min-visible", min=1, help="Valid joints a hand needs (default 4: "
                                             "WildHands' loader keeps sum > 3; the paper says 3).")] = 4,
    min_iou: Annotated[float, typer.Option("--min-iou", help="Box IoU a detection needs with the hand.")] = 0.3,
    correct: Annotated[Optional[Path], typer.Option("--correct", help="VISOR-HOS's correct.json.")] = None,
    workers: Workers = None,
    executor: Executor = RUN_OPTIONS["executor"][1],
    ray_address: RayAddress = None,
    on_error: LabelOnError = OnError.fail,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace a dataset already in OUT.")] = False,
) -> None:
    """EpicHands from WildHands' keypoints on VISOR val frames, with the paper's filter, counted."""
    from handdata.quality.epichands_testset import build, filter_counts

    run = RunOptions(workers=workers, executor=executor, ray_address=ray_address, on_error=on_error,
                     overwrite=overwrite, progress=True)
    summary = build(out, keypoints, visor_root, detections, min_visible, min_iou, correct, run)
    _print_filter(filter_counts(summary.manifest))
    typer.echo(f"epichands: {summary.manifest.counts.frames} frames at {out}")
    if summary.errors:
        for error in summary.errors[:10]:
            typer.echo("skipped item: " + str(HanddataError(error["file"], error["item"], error["reason"])), err=True)
        raise typer.Exit(1)


def _print_filter(counts: dict) -> None:
    rules = sorted({k for side in counts.values() for k in side} - {"annotated", "remaining"})
    typer.echo("  filter (hands)   " + "  ".join(f"{k:>12}" for k in ["annotated", *rules, "remaining"]))
    for side, values in counts.items():
        typer.echo(f"  {side:<16} " + "  ".join(f"{values.get(k, 0):>12}" for k in ["annotated", *rules, "remaining"]))


@epichands_app.command("audit")
@_handles_errors
def epichands_audit_command(
    dataset: Dataset,
    report: Annotated[Path, typer.Option("--report", help="Folder for flags.parquet, summary.json, report.html.")],
    min_visible: Annotated[int, typer.Option("--min-visible", min=1, help="Flag hands with fewer valid joints "
                                             "(default 4: WildHands' loader).")] = 4,
) -> None:
    """Check every hand's 2D keypoints (outside image or mask, side swap, duplicates, bones, finger order)."""
    from handdata.quality.epichands_audit import audit_dataset

    result = audit_dataset(dataset, report, min_visible=min_visible)
    typer.echo(f"{result.hands} hands checked, {result.flagged} flagged: " + ", ".join(
        f"{code} {c['hands']}" for code, c in result.counts.items() if c["hands"]))
    typer.echo(f"report: {result.report}")


# --------------------------------------------------------------------------------------------- evaluation


@app.command("eval")
@_handles_errors
def eval_command(
    dataset: Annotated[str, typer.Argument(help="The converted evaluation dataset (a folder or its pyarrow.fs URI).")],
    predictions: Annotated[Path, typer.Argument(help="Parquet file or folder (handdata.write_predictions): sample_id, "
                                                "{right,left}_joints_3d (21x3 m, camera frame, mano21) and/or "
                                                "{right,left}_joints_2d (21x2 px).")],
    protocol: Annotated[str, typer.Option("--protocol", help="handdata (default), wildhands, arctic, egoexo4d, "
                                          "assemblyhands, freihand, hamer, hot3d, dexycb, ho3d, interhand, or all "
                                          "(one line each; exit 1 when one that applies cannot score the "
                                          "predictions: it is named).")] = "handdata",
    json_path: Annotated[Optional[Path], typer.Option("--json", help="Write the report as JSON here.")] = None,
    by: Annotated[Optional[str], typer.Option("--by", help="Also score per sequence, camera, dataset or source (HInt: ego4d, epick, newdays).")] = None,
    exclude_flags: Annotated[Optional[List[str]], typer.Option("--exclude-flags", help="Leave out the hands "
                             "handdata audit flagged for this reason (repeatable; needs the audit layer).")] = None,
    workers: Workers = None,
) -> None:
    """Score predictions under a benchmark's own protocol (the report names its source and choices)."""
    from handdata.io.atomic import check_output, json_bytes, write_atomic
    from handdata.evaluation import evaluate

    if json_path is not None:
        check_output(json_path, parents=False)  # before the work: a link, a folder or a file on the way is refused
    report = evaluate(location(dataset), predictions, protocol=protocol, by=by, exclude_flags=exclude_flags or (),
                      run=RunOptions(workers=workers))
    if protocol == "all":
        _print_protocols(report)
    else:
        _print_report(report)
    if json_path is not None:
        write_atomic(json_path, json_bytes(report))
        typer.echo(f"report: {json_path}")
    if report.get("not_scored"):  # --protocol all: done, but a protocol that applies could not score them
        raise typer.Exit(1)


def _value(metrics: dict, path: tuple[str, ...]):
    value = metrics
    for part in path:
        value = value.get(part) if isinstance(value, dict) else None
    return value if isinstance(value, (int, float)) else None


def _print_report(report: dict) -> None:
    from handdata.evaluation import PROTOCOLS

    protocol = PROTOCOLS[report["protocol"]["name"]]
    typer.echo(f"{report['dataset']} under {protocol.name} ({protocol.title})")
    typer.echo(f"  source: {protocol.source}")
    counts = ", ".join(f"{k} {v}" for k, v in report["counts"].items())
    typer.echo(f"  counts: {counts}")
    metrics = report["metrics"]
    sided = {k: v for k, v in metrics.items() if isinstance(v, dict) and set(v) <= {"right", "left", "all"}}
    if sided:
        typer.echo(f"  {'metric':<22} {'right':>9} {'left':>9} {'all':>9}")
        for name, value in sided.items():
            typer.echo(f"  {name:<22} " + " ".join(f"{value.get(k):>9.3f}" if value.get(k) is not None else f"{'-':>9}"
                                                  for k in ("right", "left", "all")))
    for name, value in metrics.items():
        if name in sided:
            continue
        if isinstance(value, dict):
            shown = ", ".join(f"{k} {v:.4g}" for k, v in value.items() if isinstance(v, float) and "kpAvg" in k)
            if shown:
                typer.echo(f"  {name:<22} {shown}")
        elif value is not None and isinstance(value, float):
            typer.echo(f"  {name:<22} {value:9.3f}")
    if protocol.reproduces:
        typer.echo("  reproduces: " + "; ".join(protocol.reproduces))
    for group, part in report.get("by", {}).items():
        shown = ", ".join(f"{label} {_value(part['metrics'], key):.2f}" for label, key in protocol.headline
                          if _value(part["metrics"], key) is not None)
        typer.echo(f"  {group}: {shown or 'nothing scored'}")


def _print_protocols(report: dict) -> None:
    from handdata.evaluation import PROTOCOLS

    typer.echo(f"{report['dataset']}: every protocol that applies, one line each (why papers disagree)")
    for name, part in report["protocols"].items():
        protocol = PROTOCOLS[name]
        shown = "  ".join(f"{label} {_value(part['metrics'], key):.3f}" for label, key in protocol.headline
                          if _value(part["metrics"], key) is not None)
        typer.echo(f"  {name:<14} {shown or '-'}")
    for name, why in report["not_applicable"].items():
        typer.echo(f"  {name:<14} not applicable: {why}")
    for name, why in report["not_scored"].items():
        typer.echo(f"  {name:<14} not scored: {why}")


@app.command("submit")
@_handles_errors
def submit_command(
    benchmark: Annotated[Optional[str], typer.Argument(help="egoexo4d, assemblyhands, arctic, hot3d, dexycb, "
                                                            "ho3d or freihand.")] = None,
    dataset: Annotated[Optional[Path], typer.Argument(help="The converted dataset the predictions are for.")] = None,
    predictions: Annotated[Optional[Path], typer.Argument(help="The predictions (handdata.write_predictions).")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="The submission file to write.")] = None,
    offset: Annotated[bool, typer.Option("--offset", help="egoexo4d: wrist-relative joints, for evaluate.py "
                                         "--offset (default: absolute joints).")] = False,
    check_file: Annotated[Optional[Path], typer.Option("--check", help="Check this submission file instead "
                                                       "(with DATASET: that it covers every scored hand).")] = None,
) -> None:
    """Write a benchmark's submission file, or check one before upload."""
    from handdata.evaluation.submit import BENCHMARKS, check, submit

    if check_file is not None:
        known = set(BENCHMARKS)
        if benchmark is not None and benchmark not in known and dataset is None:
            benchmark, dataset = None, Path(benchmark)  # handdata submit --check FILE DATASET
        result = check(check_file, benchmark, dataset, offset if offset else None)
        for fact in result.facts:
            typer.echo(f"  {fact}")
        for problem in result.problems[:20]:
            typer.echo(f"problem: {problem}", err=True)
        typer.echo(f"{check_file}: {result.benchmark} submission " + ("ok" if result.ok else
                                                                       f"{len(result.problems)} problem(s)"))
        if not result.ok:
            raise typer.Exit(1)
        return
    if benchmark is None or dataset is None or predictions is None or out is None:
        raise HanddataError(None, None, "usage: handdata submit BENCHMARK DATASET PREDICTIONS --out FILE, or "
                                        "handdata submit --check FILE [BENCHMARK] [DATASET]")
    from handdata.io.atomic import check_output

    summary = submit(benchmark, dataset, predictions, check_output(out, parents=False), offset=offset)
    typer.echo(f"{summary.hands} hands in {summary.frames} frames: {summary.out}")
    for note in summary.notes:
        typer.echo(f"  {note}")


@app.command("overlap", context_settings={"ignore_unknown_options": True})
@_handles_errors
def overlap_command(
    items: Annotated[List[str], typer.Argument(help="TRAIN... --against EVAL...: handdata dataset folders.",
                                               metavar="DATASET... --against DATASET...")],
    out: Annotated[Optional[Path], typer.Option("--out", help="Write the shared sample ids to this Parquet file.")] = None,
    max_hamming: Annotated[int, typer.Option("--max-hamming", min=0, max=4, help="Perceptual-hash distance (bits) "
                                             "of a re-encoded copy.")] = 4,
    workers: Workers = None,
    executor: Executor = RUN_OPTIONS["executor"][1],
    ray_address: RayAddress = None,
) -> None:
    """Frames training datasets share with evaluation datasets: same source frame, same bytes, same picture."""
    from handdata.evaluation.overlap import overlap

    if items.count("--against") != 1:
        raise HanddataError(None, None, "usage: handdata overlap TRAIN... --against EVAL... (one --against)")
    split = items.index("--against")
    train, evaluation = items[:split], items[split + 1:]
    unknown = [x for x in items if x.startswith("--") and x != "--against"]
    if unknown:
        raise HanddataError(None, None, f"unknown option {unknown[0]}")
    run = RunOptions(workers=workers, executor=executor, ray_address=ray_address, progress=True)
    report = overlap(train, evaluation, out=out, max_hamming=max_hamming, run=run)
    typer.echo(f"  {'train':<28} {'eval':<28} {'rows':>13} {'same frame':>10} {'bytes':>6} {'picture':>7} "
               f"{'eval shared':>11}")
    for pair in report.pairs:
        rows = f"{pair.train_rows}/{pair.eval_rows}"
        share = f"{pair.eval_rows_shared} ({100 * pair.eval_rows_shared / max(pair.eval_rows, 1):.1f}%)"
        typer.echo(f"  {_short(pair.train):<28} {_short(pair.eval):<28} {rows:>13} {pair.counts['identity']:>10} "
                   f"{pair.counts['bytes']:>6} {pair.counts['perceptual']:>7} {share:>11}")
    typer.echo("  (rows: shared rows / rows of the evaluation set; same frame: frames both name; bytes: identical "
               "images; picture: image pairs that are the same picture re-encoded)")
    typer.echo(("shared ids: " + str(report.out)) if report.overlaps and report.out else
               "frames are shared (--out FILE writes their ids)" if report.overlaps else "no shared frames")
    if report.overlaps:
        raise typer.Exit(1)


def _short(path: str, width: int = 28) -> str:
    return path if len(path) <= width else "..." + path[-(width - 3):]


@app.command("preview")
@_handles_errors
def preview_command(dataset: DatasetOrUri,
                    out: Annotated[Path, typer.Option("--out", help="The sheet to write (.png or .jpg); a .json "
                                                      "beside it lists the tiles.")],
                    n: Annotated[int, typer.Option("--n", min=1, help="Rows to show, taken evenly.")] = 16,
                    layers: Annotated[Optional[List[str]], typer.Option("--layers", help="Label layers to draw "
                                                                        "(repeatable).")] = None) -> None:
    """A contact sheet: rows with their joints, boxes, masks and label layers drawn, a legend, sample ids."""
    from handdata.tools.preview import preview

    summary = preview(location(dataset), out, n=n, layers=layers or ())
    typer.echo(f"{len(summary.tiles)} rows: {summary.path}")


@app.command("export-images")
@_handles_errors
def export_images_command(dataset: DatasetOrUri,
                          directory: Annotated[Path, typer.Argument(help="Where to write the images.")]) -> None:
    """Write the images as files named by sample_id, with image_list.txt (a detector's input)."""
    from handdata.tools.export import export_images

    summary = export_images(location(dataset), directory)
    typer.echo(f"{summary.images} images ({summary.bytes / 1e6:.1f} MB) in {directory}; list: "
               f"{directory / 'image_list.txt'}, ids: {directory / 'sample_ids.tsv'}")


export_app = typer.Typer(no_args_is_help=True, help="Export datasets in a training repository's own format.")
app.add_typer(export_app, name="export")


@export_app.command("hamer")
@_handles_errors
def export_hamer_command(
    datasets: Annotated[List[Path], typer.Argument(help="handdata dataset folders.")],
    out: Annotated[Path, typer.Option("--out", help="The export folder: <name>/{000000..}.tar per dataset, "
                                      "datasets_tar.yaml beside them.")],
    name: Annotated[Optional[List[str]], typer.Option("--name", help="The folder name of each dataset, in order "
                                                      "(repeatable; default {dataset}-{split}); its YAML key is it "
                                                      "upper-cased.")] = None,
    shard_size: Annotated[int, typer.Option("--shard-size", min=1, help="Samples (images) per tar shard.")] = 1000,
    mano_dir: Annotated[Optional[Path], typer.Option("--mano-dir", help="The folder holding your MANO_RIGHT.pkl and "
                                                     "MANO_LEFT.pkl: writes hand_pose and betas (without it HaMeR "
                                                     "trains on the 2D and 3D keypoints).")] = None,
    box_scale: Annotated[float, typer.Option("--box-scale", help="HaMeR's scale: this times the hand's joint box "
                                             "(2.0: the crop HaMeR's demo and HInt evaluation take).")] = 2.0,
    mix: Annotated[Optional[str], typer.Option("--mix", help="Also write mix_<MIX>.yaml, a training mix: hamer "
                                               "(HaMeR's released sets and these), wilor (WiLoR's), exports (these "
                                               "only).")] = None,
    weight: Annotated[Optional[float], typer.Option("--weight", min=0.0, help="Each export's weight in the mix "
                                                    "(default 0.05, or the base mix's own for a name it has).")] = None,
    limit: Annotated[Optional[int], typer.Option("--limit", min=1, help="Only each dataset's first N rows.")] = None,
) -> None:
    """Webdataset tar shards HaMeR's and WiLoR's own training readers take unchanged (docs/hamer.md)."""
    from handdata.tools.hamer import export_hamer

    result = export_hamer(datasets, out, names=name, shard_size=shard_size, mano_dir=mano_dir, box_scale=box_scale,
                          mix=mix, weight=weight, limit=limit)
    for e in result.exports:
        dropped = ", ".join(f"{k} {v}" for k, v in sorted(e.dropped.items()))
        typer.echo(f"{e.key}: {e.hands_total} hands (right {e.hands['right']}, left {e.hands['left']}) of "
                   f"{e.valid_hands} valid, in {e.samples} samples of {e.images} images, {len(e.shards)} shards "
                   f"({e.bytes / 1e6:.1f} MB) at {e.folder}" + (f"; not written: {dropped}" if dropped else "")
                   + ("" if e.status == "exported" else f" ({e.status})"))
        kept = e.hands_total - e.filters["filter_numkp"]
        hits = "; ".join(f"{k} {v}" for k, v in e.filters.items() if v) or "none changes a hand"
        typer.echo(f"  HaMeR's read-time filters (low1): {kept} hands trained on; {hits}")
    typer.echo(f"entries: {result.tar_config}" + (f"; mix: {result.mix}" if result.mix else "")
               + " (docs/hamer.md: add them to HaMeR's configs)")


# ---------------------------------------------------------------------------------------- inspect, check


@app.command("info")
@_handles_errors
def info_command(dataset: DatasetOrUri,
                 as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False) -> None:
    """Summarize a dataset: source, rows, shards, counts, layers, errors."""
    from handdata.quality.validate import info

    summary = info(location(dataset))
    if as_json:
        typer.echo(json.dumps(summary, indent=1))
        return
    source = summary["source"]
    options = ", ".join(f"{k}={v}" for k, v in source.get("options", {}).items() if v is not None)
    typer.echo(f"{summary['dataset']}: {source['dataset']} ({options}), images {source['images']}")
    typer.echo(f"  {summary['rows']} frames in {summary['shards']} shards, {summary['bytes'] / 1e6:.1f} MB, "
               f"schema v{summary['schema_version']}, handdata {summary['handdata_version']}")
    counts = summary["counts"]
    for side in ("right", "left"):
        c = counts[side]
        typer.echo(f"  {side}: {c['valid']} valid, {c['with_3d']} with 3D, {c['with_mask']} with mask")
    if counts.get("skipped"):
        typer.echo("  skipped: " + ", ".join(f"{k} {v}" for k, v in counts["skipped"].items()))
    if summary["source"].get("dataset") == "epichands":
        from handdata.quality.epichands_testset import filter_counts

        _print_filter(filter_counts(read_manifest_for_info(dataset)))
    for name, layer in summary["layers"].items():
        counts = layer.get("counts", {})
        shown = ", ".join(f"{k} {v}" for k, v in counts.items() if not isinstance(v, list))
        typer.echo(f"  layer {name} ({layer.get('stage')}): {shown}")
    typer.echo(f"  layers: {', '.join(summary['layers']) or 'none'}; errors recorded: {summary['errors']}")


@app.command("validate")
@_handles_errors
def validate_command(dataset: DatasetOrUri,
                     workers: Workers = None, executor: Executor = RUN_OPTIONS["executor"][1],
                     ray_address: RayAddress = None,
                     root: Annotated[Optional[Path], typer.Option("--root", help="--images reference datasets: where "
                                     "the source tree is now, if it moved since the conversion.")] = None,
                     source: Annotated[Optional[Path], typer.Option("--source", help="The source ROOT: say which "
                                       "units' input files changed since the conversion.")] = None) -> None:
    """Check shards against the manifest and the schema; decode every image; with --source, the source files."""
    from handdata.quality.validate import validate

    report = validate(location(dataset), RunOptions(workers=workers, executor=executor, ray_address=ray_address,
                                                    progress=True),
                      root=root, source=source)
    for problem in report.problems:
        typer.echo(problem, err=True)
    status = "ok" if report.ok else f"{len(report.problems)} problem(s)"
    typer.echo(f"{dataset}: {report.rows} rows, {report.images} images decoded, {report.shards} shards: {status}")
    if not report.ok:  # a check that found problems, as verify and submit --check (a bad manifest is 2)
        raise typer.Exit(1)


@app.command("audit")
@_handles_errors
def audit_command(dataset: Annotated[Path, typer.Argument(help="A handdata dataset folder.")],
                  report: Annotated[Path, typer.Option("--report", help="The folder for flags.parquet, summary.json "
                                                       "and report.html.")],
                  layer: Annotated[bool, typer.Option("--layer/--no-layer", help="Write the audit label layer "
                                                      "(loaders and eval can then leave flagged hands out).")] = True,
                  workers: Workers = None, executor: Executor = RUN_OPTIONS["executor"][1],
                  ray_address: RayAddress = None) -> None:
    """Check every hand's labels (3D bones, 2D against 3D, time, sides, 2D shape): a reason per flagged hand."""
    from handdata.quality.audit import audit

    result = audit(dataset, report, layer=layer,
                   run=RunOptions(workers=workers, executor=executor, ray_address=ray_address, progress=True))
    for reason, count in result.counts.items():
        if count:
            typer.echo(f"  {reason:<16} {count} hands")
    typer.echo(f"{dataset}: {result.hands} hands, {result.flagged} flagged; report: {result.report}"
               + ("; layer: audit" if layer else ""))


@app.command("verify")
@_handles_errors
def verify_command(source: Annotated[str, typer.Argument(help="The source (arctic, hot3d, egoexo4d, ...).")],
                   downloads: Annotated[Path, typer.Argument(help="The download folder the list's paths are under.")],
                   checksums: Annotated[Optional[Path], typer.Option("--checksums", help="The release's integrity "
                                        "list: ARCTIC's bash/assets/checksum.json, OakInk's docs/checksum.json, "
                                        "HOT3D's download-URL JSON, Ego-Exo4D's manifest.json. Without it: the "
                                        "converter's discovery, per split.")] = None,
                   workers: Workers = None) -> None:
    """Check a download against the release's checksums (or its expected files): exit 1 when any file is missing,
    truncated, different or extra."""
    from handdata.quality.verify import verify

    report = verify(source, downloads, checksums, workers=workers, progress=True)
    for purpose, count in sorted(report.purposes.items()):
        typer.echo(f"  {count:>6}  {purpose}")
    by_status: dict[str, int] = {}
    for problem in report.problems:
        by_status[problem["status"]] = by_status.get(problem["status"], 0) + 1
    for problem in report.problems[:50]:
        typer.echo(f"{problem['status']}: {problem['path']} ({problem['detail']})", err=True)
    if len(report.problems) > 50:
        typer.echo(f"... and {len(report.problems) - 50} more", err=True)
    summary = ", ".join(f"{n} {status}" for status, n in sorted(by_status.items())) or "all hold"
    typer.echo(f"{downloads}: {report.listed} listed ({report.kind}), {report.cached} from the cache, "
               f"{report.hashed_bytes / 1e6:.0f} MB hashed: {summary}")
    if not report.ok:
        raise typer.Exit(1)


@app.command("demo")
@_handles_errors
def demo_command(directory: Annotated[Path, typer.Argument(help="Where to write the demo.")] = Path("demo"),
                 workers: Workers = None) -> None:
    """Every source on sample data: convert, label, EpicHands and its audit, eval, loader, validate."""
    from handdata.tools.demo import run_demo

    result = run_demo(directory, workers=workers, progress=False)
    typer.echo(f"{'dataset':<18} {'frames':>7} {'hands':>6} {'with 3D':>8} {'with mask':>10} {'with grasp':>11} "
               f"{'MB':>7} {'seconds':>8}  validate")
    for line in result.lines:
        typer.echo(f"{line.name:<18} {line.frames:>7} {line.hands:>6} {line.with_3d:>8} {line.with_mask:>10} "
                   f"{line.with_grasp:>11} {line.megabytes:>7.1f} {line.seconds:>8.1f}  "
                   f"{'ok' if line.valid else '; '.join(line.problems[:2])}")
    typer.echo("baseline (the mean training hand at the GT wrist), handdata eval --protocol all:")
    for name, report in result.evaluations.items():
        own, wildhands = report["protocols"]["handdata"], report["protocols"].get("wildhands")
        metrics = own["metrics"]
        shown = [f"{key} {metrics[key]['all']:.1f}" for key in ("mpjpe_mm", "pa_mpjpe_mm", "l2_crop224_px")
                 if key in metrics and metrics[key]["all"] is not None]
        if wildhands is not None and wildhands["metrics"].get("pix_err/h") is not None:
            shown.append(f"wildhands pix_err {wildhands['metrics']['pix_err/h']:.2f}")
        challenge = report["protocols"].get("hot3d")
        if challenge is not None and challenge["metrics"]["MPJPE"] is not None:
            shown.append(f"hot3d MPJPE {challenge['metrics']['MPJPE']:.1f}, PCK-AUC {challenge['metrics']['PCK_AUC']:.1f}")
        for benchmark, metric, label in (("dexycb", ("procrustes", "mpjpe_mm"), "PA-MPJPE mm"),
                                         ("ho3d", ("xyz_procrustes_al_mean3d",), "PA err cm")):
            value = report["protocols"].get(benchmark, {}).get("metrics", {})
            for key in metric:
                value = value.get(key) if isinstance(value, dict) else None
            if value is not None:
                shown.append(f"{benchmark} {label} {value:.2f}")
        hamer = report["protocols"].get("hamer")
        if hamer is not None and name == "hint":
            shown.append(f"hamer PCK@0.1 {hamer['metrics']['ALL']['kpAvg_pck_0.1']:.3f}")
        benchmark = report["protocols"].get(name) if name in ("interhand", "freihand") else None
        if benchmark is not None:  # the benchmark's own headline numbers
            from handdata.evaluation import PROTOCOLS

            shown += [f"{name} {label} {_value(benchmark['metrics'], path):.2f}" for label, path in
                      PROTOCOLS[name].headline[:2] if _value(benchmark["metrics"], path) is not None]
        counts = own["counts"]
        scored = counts["hands_predicted"] if name.endswith("unflagged") else counts["hands"]
        typer.echo(f"  {name:<20} {', '.join(shown)} ({scored} hands) -> "
                   f"{directory / 'eval' / (name + '_mean_hand.json')}")
    typer.echo("training frames in HInt (handdata overlap):")
    for pair in result.overlap:
        found = ", ".join(f"{k} {v}" for k, v in pair.counts.items() if v) or "none"
        typer.echo(f"  {Path(pair.eval).name} <- {Path(pair.train).name}: {pair.eval_rows_shared} of {pair.eval_rows} "
                   f"frames are training frames ({found})")
    pairs, objects = result.object_overlap
    for pair in pairs:
        found = ", ".join(f"{k} {v}" for k, v in pair.counts.items() if v) or "none"
        typer.echo(f"YCB objects, not frames: {Path(pair.eval).name} <- {Path(pair.train).name}: {pair.eval_rows_shared} "
                   f"of {pair.eval_rows} frames shared ({found}); objects in both: {', '.join(objects) or 'none'}")
    typer.echo(f"torch loader: {result.loader}")
    typer.echo(f"EpicHands audit report: {result.audit_report}")
    typer.echo(f"previews: {directory / 'previews'}; raw sample trees: {directory / 'raw'}; "
               f"{result.seconds:.0f} s in all")
    typer.echo(f"next: handdata info {directory / 'arctic_p2'}; notebooks/explore_shards.ipynb")
    if not result.ok:
        raise typer.Exit(2)


def read_manifest_for_info(dataset: str):
    from handdata.dataset.manifest import read_manifest

    return read_manifest(dataset)


GLOBAL_FLAGS = ("--debug", "--verbose", "-v")  # the callback's flags, taken wherever they are put


def run(args: list[str]) -> None:
    """The command line `args` (the console script's: handdata.cli.main)."""
    options_end = args.index("--") if "--" in args else len(args)
    flags = [a for a in args[:options_end] if a in GLOBAL_FLAGS]
    rest = [a for k, a in enumerate(args) if not (k < options_end and a in GLOBAL_FLAGS)]
    sys.stdout = _ReaderAware(sys.stdout)
    code = 0
    try:
        try:
            app(args=flags + rest, prog_name="handdata")
        except SystemExit as exc:
            code = exc.code
        sys.stdout.flush()
    except _StdoutClosed:  # the reader went away (| head): nothing more to say, and no error of its own
        devnull = os.open(os.devnull, os.O_WRONLY)  # the interpreter's last flush then finds no broken pipe
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    sys.exit(code)


class _StdoutClosed(BaseException):
    """stdout's reader closed it. A BaseException: typer's own handler of a broken pipe (exit 1) and the commands'
    handlers of errors let it through to `run`."""


class _ReaderAware:
    """sys.stdout, whose writes raise _StdoutClosed when the reader has gone (a BrokenPipeError)."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text):
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            raise _StdoutClosed from None

    def flush(self):
        try:
            self._stream.flush()
        except BrokenPipeError:
            raise _StdoutClosed from None

    def __getattr__(self, name):
        return getattr(self._stream, name)


def main() -> None:
    """`python -m handdata.cli.app`: the commands, with Ctrl-C said in one line (the console script is
    handdata.cli.main, which also turns a broken install into one line)."""
    from handdata.cli.interrupt import interrupted

    try:
        run(sys.argv[1:])
    except KeyboardInterrupt:
        interrupted()


if __name__ == "__main__":
    main()
