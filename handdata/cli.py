"""The `handdata` command (DESIGN.md §3): each command parses options, calls one library function, prints.

Exit codes: 0 done; 1 done, but items were skipped under --on-error skip; 2 bad input or usage (one line naming
the file and what was wrong); 3 an internal error (a bug: rerun with --debug for the traceback).
"""

from __future__ import annotations

import functools
import json
import logging
from pathlib import Path
from typing import Annotated, Callable, List, Optional

import typer

from handdata.converters import arctic, assemblyhands, ego4d, visor
from handdata.errors import HanddataError, ImageMode, OnError

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                  help="Egocentric hand-pose datasets as one kind of Parquet shard.")
convert_app = typer.Typer(no_args_is_help=True, help="Convert a source dataset into handdata shards.")
app.add_typer(convert_app, name="convert")

_state = {"debug": False}


@app.callback()
def _main(debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks.")] = False,
          verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log progress details.")] = False) -> None:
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

Workers = Annotated[Optional[int], typer.Option("--workers", min=1, help="Worker processes (default: all cores).")]
Executor = Annotated[str, typer.Option("--executor", help="local (process pool) or ray.")]
RayAddress = Annotated[Optional[str], typer.Option("--ray-address", help="Ray cluster address (with --executor ray).")]
Images = Annotated[ImageMode, typer.Option("--images", help="embed the source bytes, or reference ROOT paths.")]
OnErrorOpt = Annotated[OnError, typer.Option("--on-error", help="fail at the first bad item, or skip and record it.")]
Overwrite = Annotated[bool, typer.Option("--overwrite", help="Replace a dataset already in OUT.")]
Limit = Annotated[Optional[int], typer.Option("--limit", min=1, help="Convert only the first N units (a quick look).")]


def _convert(source: str, root: Path, out: Path, options, workers, executor, ray_address, images, on_error,
             overwrite, limit) -> None:
    from handdata.run import convert

    if ray_address is not None and executor != "ray":
        raise HanddataError(None, None, "--ray-address goes with --executor ray")
    summary = convert(source, root, out, options, workers=workers, executor=executor, images=images,
                      on_error=on_error, overwrite=overwrite, limit=limit, progress=True)
    manifest = summary.manifest
    counts = manifest["counts"]
    size_mb = sum(s["bytes"] for s in manifest["shards"]) / 1e6
    typer.echo(f"{source}: {counts['frames']} frames in {len(manifest['shards'])} shards ({size_mb:.1f} MB) at "
               f"{out}; units: {summary.converted} converted, {summary.resumed} already done")
    hands = ", ".join(f"{side} {counts[side]['valid']} valid / {counts[side]['with_3d']} 3D / "
                      f"{counts[side]['with_mask']} mask" for side in ("right", "left"))
    typer.echo(f"hands: {hands}")
    if counts["skipped"]:
        typer.echo("skipped: " + ", ".join(f"{k} {v}" for k, v in counts["skipped"].items()))
    if summary.errors:
        for error in summary.errors[:10]:
            typer.echo("skipped item: " + str(HanddataError(error["file"], error["item"], error["reason"])), err=True)
        if len(summary.errors) > 10:
            typer.echo(f"... and {len(summary.errors) - 10} more (manifest.json 'errors')", err=True)
        raise typer.Exit(1)


@convert_app.command("arctic")
@_handles_errors
def convert_arctic(
    root: Annotated[Path, typer.Argument(help="ARCTIC's arctic_data/data folder.")],
    out: Annotated[Path, typer.Argument(help="Output dataset folder.")],
    protocol: Annotated[arctic.Protocol, typer.Option(help="p2: egocentric view 0; p1: allocentric views 1-8.")] = arctic.Protocol.p2,
    split: Annotated[arctic.Split, typer.Option(help="Split to convert.")] = arctic.Split.train,
    image_set: Annotated[arctic.ImageSet, typer.Option(help="cropped (what WildHands trains on) or full resolution.")] = arctic.ImageSet.cropped,
    processed: Annotated[Optional[Path], typer.Option(help="Folder of processed sequences <sid>/<seq>.npy, read when there is no split file.")] = None,
    workers: Workers = None, executor: Executor = "local", ray_address: RayAddress = None,
    images: Images = ImageMode.embed, on_error: OnErrorOpt = OnError.fail, overwrite: Overwrite = False,
    limit: Limit = None,
) -> None:
    """ARCTIC: both hands, 2D + 3D joints, MANO, intrinsics; one row per image and view."""
    options = arctic.Options(protocol=protocol, split=split, image_set=image_set, processed=processed)
    _convert("arctic", root, out, options, workers, executor, ray_address, images, on_error, overwrite, limit)


@convert_app.command("assemblyhands")
@_handles_errors
def convert_assemblyhands(
    root: Annotated[Path, typer.Argument(help="The folder holding annotations/ and images/.")],
    out: Annotated[Path, typer.Argument(help="Output dataset folder.")],
    split: Annotated[assemblyhands.Split, typer.Option(help="Split to convert.")] = assemblyhands.Split.train,
    workers: Workers = None, executor: Executor = "local", ray_address: RayAddress = None,
    images: Images = ImageMode.embed, on_error: OnErrorOpt = OnError.fail, overwrite: Overwrite = False,
    limit: Limit = None,
) -> None:
    """AssemblyHands egocentric: both hands, 2D + 3D joints, intrinsics; one row per image."""
    options = assemblyhands.Options(split=split)
    _convert("assemblyhands", root, out, options, workers, executor, ray_address, images, on_error, overwrite, limit)


@convert_app.command("visor")
@_handles_errors
def convert_visor(
    root: Annotated[Path, typer.Argument(help="The folder holding GroundTruth-SparseAnnotations/.")],
    out: Annotated[Path, typer.Argument(help="Output dataset folder.")],
    split: Annotated[visor.Split, typer.Option(help="Split to convert.")] = visor.Split.train,
    correct: Annotated[Optional[Path], typer.Option(help="VISOR-HOS's correct.json (fixes of in_contact_object).")] = None,
    classes: Annotated[Optional[Path], typer.Option(help="EPIC_100_noun_classes_v2.csv (default: ROOT/EPIC_100_noun_classes_v2.csv).")] = None,
    workers: Workers = None, executor: Executor = "local", ray_address: RayAddress = None,
    images: Images = ImageMode.embed, on_error: OnErrorOpt = OnError.fail, overwrite: Overwrite = False,
    limit: Limit = None,
) -> None:
    """EPIC-KITCHENS VISOR: hand masks (on-hand gloves merged) and contact; one row per annotated frame."""
    options = visor.Options(split=split, correct=correct, classes=classes)
    _convert("visor", root, out, options, workers, executor, ray_address, images, on_error, overwrite, limit)


@convert_app.command("ego4d")
@_handles_errors
def convert_ego4d(
    root: Annotated[Path, typer.Argument(help="The folder holding ego4d.json and full_scale/ (the CLI's v2/).")],
    out: Annotated[Path, typer.Argument(help="Output dataset folder.")],
    frames: Annotated[Optional[Path], typer.Option(help="CSV of video_uid,frame (0-based canonical index).")] = None,
    scenarios: Annotated[Optional[List[str]], typer.Option("--scenarios", help="A scenario name (repeatable), exact.")] = None,
    kitchen: Annotated[bool, typer.Option("--kitchen", help="The kitchen and food-preparation scenarios.")] = False,
    every: Annotated[float, typer.Option(min=0.001, help="Seconds between frames sampled by scenario.")] = 1.0,
    max_per_video: Annotated[Optional[int], typer.Option(min=1, help="At most N frames a video, spread evenly.")] = None,
    workers: Workers = None, executor: Executor = "local", ray_address: RayAddress = None,
    images: Images = ImageMode.embed, on_error: OnErrorOpt = OnError.fail, overwrite: Overwrite = False,
    limit: Limit = None,
) -> None:
    """Ego4D: frames of the canonical videos (JPEG q95), for pseudo-labelling; no hands, no intrinsics."""
    options = ego4d.Options(frames=frames, scenarios=tuple(scenarios or ()), kitchen=kitchen, every=every,
                            max_per_video=max_per_video)
    _convert("ego4d", root, out, options, workers, executor, ray_address, images, on_error, overwrite, limit)


@app.command("export-images")
@_handles_errors
def export_images_command(dataset: Annotated[Path, typer.Argument(help="A handdata dataset folder.")],
                          directory: Annotated[Path, typer.Argument(help="Where to write the images.")]) -> None:
    """Write the images as files named by sample_id, with image_list.txt (a detector's input)."""
    from handdata.export import export_images

    summary = export_images(dataset, directory)
    typer.echo(f"{summary.images} images ({summary.bytes / 1e6:.1f} MB) in {directory}; list: "
               f"{directory / 'image_list.txt'}, ids: {directory / 'sample_ids.tsv'}")


# ---------------------------------------------------------------------------------------- inspect, check


@app.command("info")
@_handles_errors
def info_command(dataset: Annotated[Path, typer.Argument(help="A handdata dataset folder.")],
                 as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False) -> None:
    """Summarize a dataset: source, rows, shards, counts, layers, errors."""
    from handdata.validate import info

    summary = info(dataset)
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
    typer.echo(f"  layers: {', '.join(summary['layers']) or 'none'}; errors recorded: {summary['errors']}")


@app.command("validate")
@_handles_errors
def validate_command(dataset: Annotated[Path, typer.Argument(help="A handdata dataset folder.")],
                     workers: Workers = None) -> None:
    """Check shards against the manifest and the schema; decode every image."""
    from handdata.validate import validate

    report = validate(dataset, workers=workers)
    for problem in report.problems:
        typer.echo(problem, err=True)
    status = "ok" if report.ok else f"{len(report.problems)} problem(s)"
    typer.echo(f"{dataset}: {report.rows} rows, {report.images} images decoded, {report.shards} shards: {status}")
    if not report.ok:
        raise typer.Exit(2)


@app.command("demo")
@_handles_errors
def demo_command(directory: Annotated[Path, typer.Argument(help="Where to write the demo.")] = Path("demo"),
                 workers: Workers = None) -> None:
    """Write sample ARCTIC, AssemblyHands and VISOR trees, convert them, validate, and draw previews."""
    from handdata.demo import run_demo

    result = run_demo(directory, workers=workers, progress=True)
    typer.echo(f"sample raw trees: {result.raw}")
    for name, summary in result.runs.items():
        counts = summary.manifest["counts"]
        report = result.reports[name]
        typer.echo(f"{name}: {counts['frames']} frames, right {counts['right']['valid']} / left "
                   f"{counts['left']['valid']} hands ({counts['right']['with_3d'] + counts['left']['with_3d']} with 3D) "
                   f"-> {summary.out}; validate: "
                   f"{'ok' if report.ok else report.problems}; preview: {result.previews[name]}")
    typer.echo(f"next: handdata info {directory / 'arctic_p2'}")
    if not all(r.ok for r in result.reports.values()):
        raise typer.Exit(2)


def main() -> None:
    app(prog_name="handdata")


if __name__ == "__main__":
    main()
