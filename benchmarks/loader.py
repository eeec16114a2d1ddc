"""Benchmark: hand-crop samples per second from shards, against the loose-file loading WildHands does.

Writes an ARCTIC p2 tree of full-resolution ego frames (2800x2000 textured JPEGs, where a hand crop of ~600 px
lets the decoder work at 1/2), converts it, and times, for the same hands and the same crop boxes:
- baseline: cv2.imread of the loose JPEG (a full decode) + the same affine crop to 224 + BGR->RGB, as a torch
  Dataset in a DataLoader (what WildHands' dataset classes do);
- map-style: HandCropDataset in random order (a DataLoader with shuffle), reduced decode on and off, with the
  axis-aligned box crops and with perspective crops (crop="perspective": a virtual camera turned to the hand, one
  cv2.remap through the source camera);
- streaming: FrameStream (row groups in a seeded order), reduced decode on and off;
each with 1 and 2 workers, and the floor: decoding the same JPEG bytes at the scale the loader uses, nothing
else. It prints samples/s, the ratios, and the peak RSS of the main process and the workers.
Then WildHands frames (`handdata.loaders.wildhands`: the 224 px letterbox and both hands' crops per frame), for
the same frames: the baseline is WildHands' own loading of the loose JPEG (read_img: cv2.imread, RGB, float32;
rgb_processing: the full-resolution blur and the letterbox warp; crop_and_pad twice), and a bare one (cv2.imread
and three warps, no blur); the adapter in both fidelities, map-style and streaming (FrameStream, items="frames");
the floor of each fidelity: its one decode per frame (official: the full image, as read_img; sharp: at the JPEG
reduction its finest output needs), in a DataLoader with the same workers, nothing else made or sent back.
Run: python benchmarks/loader.py [--frames 600] [--skip-crops]
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from floors import load, median, ratio


def write_dataset(folder: Path, frames: int) -> Path:
    import handdata
    from handdata.samples.arctic import write_arctic_sample

    per_sequence = min(100, frames)
    splits = {"train": [f"s01/box_grab_{i:02d}" for i in range(-(-frames // per_sequence))], "val": [], "test": []}
    root = folder / "arctic_data" / "data"
    write_arctic_sample(root, num_frames=per_sequence + 20, splits=splits, protocols=("p2",), image_sets=("full",),
                        texture=True, jpeg_quality=90, seed=2)
    handdata.convert("arctic", root, folder / "out", image_set="full", workers=2)
    return folder / "out"


def rate(loader) -> float:
    start, n = time.perf_counter(), 0
    for batch in loader:
        n += len(batch["image"])
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--skip-crops", action="store_true", help="only the WildHands frames")
    parser.add_argument("--repeat", type=int, default=5, help="runs of each WildHands loader, interleaved (medians)")
    parser.add_argument("--small", action="store_true", help="CI's size: 32 frames, only the WildHands streams "
                        "and their floors with 2 workers, 2 runs")
    args = parser.parse_args()
    if args.small:
        args.frames, args.skip_crops, args.repeat = 32, True, 2
    with tempfile.TemporaryDirectory(prefix="handdata-bench-") as tmp:
        out = write_dataset(Path(tmp), args.frames)
        if not args.skip_crops:
            crop_rates(out, args)
        wildhands_rates(out, args)


def crop_rates(out: Path, args) -> None:
    import torch
    from torch.utils.data import DataLoader, Dataset

    import handdata
    from handdata.loaders.crops import HandCrops, decode_scale
    from handdata.loaders.torch import FrameStream, HandCropDataset, StreamLoader

    if True:
        crops = HandCrops(out)
        ds = handdata.open(out, decode=False)
        root = Path(ds.metadata.source.root)
        hands = []  # (loose file, crop box) of every hand, the boxes as the loader computes them
        for d, row, side in crops.index:
            r = ds[int(row)]
            hands.append((root / r["image"]["path"], crops.crop_box(r, "right" if side == 0 else "left")))
        sides = [b[2] - b[0] for _, b in hands]
        print(f"{len(hands)} hands in {len(ds)} frames of {ds[0]['image_width']}x{ds[0]['image_height']}; crop side "
              f"{np.median(sides):.0f} px median; decode scale {np.bincount([decode_scale(s) for s in sides]).nonzero()[0].tolist()}")
        for path, _ in hands:
            path.read_bytes()  # warm the page cache for both sides

        class Loose(Dataset):  # WildHands' way: read the file, decode all of it, crop
            def __len__(self):
                return len(hands)

            def __getitem__(self, i):
                path, box = hands[i]
                image = cv2.imread(str(path))
                s = 224 / (box[2] - box[0])
                crop = cv2.warpAffine(image, np.array([[s, 0, -box[0] * s], [0, s, -box[1] * s]]), (224, 224))
                return {"image": cv2.cvtColor(crop, cv2.COLOR_BGR2RGB)}

        flags = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                 8: cv2.IMREAD_REDUCED_COLOR_8}
        decoding = 0.0
        for (d, row, side), s in zip(crops.index, sides):  # one image in memory at a time: only decoding is timed
            data = ds[int(row)]["image"]["bytes"]
            start = time.perf_counter()
            cv2.imdecode(np.frombuffer(data, np.uint8), flags[decode_scale(s)])
            decoding += time.perf_counter() - start
        floor = len(sides) / decoding
        del crops
        before = int([line for line in Path("/proc/self/status").read_text().splitlines()
                      if line.startswith("VmRSS")][0].split()[1]) / 1024
        rows = []
        for workers in (1, 2):
            kw = {"batch_size": args.batch_size, "num_workers": workers}
            baseline = rate(DataLoader(Loose(), shuffle=True, **kw))
            figures = {"baseline": baseline}
            for reduced in (True, False):
                tag = "reduced" if reduced else "full decode"
                figures[f"map {tag}"] = rate(DataLoader(HandCropDataset(out, reduced_decode=reduced), shuffle=True, **kw))
                figures[f"map perspective {tag}"] = rate(DataLoader(HandCropDataset(
                    out, reduced_decode=reduced, crop="perspective"), shuffle=True, **kw))
                figures[f"stream {tag}"] = rate(StreamLoader(FrameStream(out, batch_size=args.batch_size,
                                                                         reduced_decode=reduced), num_workers=workers))
            rows.append((workers, figures))
        children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        main_rss = int([line for line in Path("/proc/self/status").read_text().splitlines()
                        if line.startswith("VmHWM")][0].split()[1]) / 1024
        print(f"floor: decoding the same JPEGs at the scale used, one process: {floor:.0f} /s")
        for workers, figures in rows:
            base = figures["baseline"]
            print(f"\n{workers} worker(s): baseline {base:.0f} samples/s")
            for name, value in figures.items():
                if name != "baseline":
                    print(f"  {name:<20} {value:7.0f} samples/s  {value / base:5.2f}x baseline")
            print(f"  loader / floor (1 process equivalent): stream reduced {figures['stream reduced'] / workers / floor:.2f}"
                  f" of the decode-only rate")
        status = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines() if ":" in line)
        print(f"\npeak RSS: main {main_rss:.0f} MB ({before:.0f} MB before the loaders started; now "
              f"{int(status['RssAnon'].split()[0]) / 1024:.0f} MB anonymous, {int(status['RssFile'].split()[0]) / 1024:.0f} MB "
              f"file-backed: the memory-mapped shards, page cache that the kernel reclaims), largest worker "
              f"{children:.0f} MB (forked from the main process: its pages count too)")
        print("targets: stream >= 1.5x baseline with the reduced decode, never slower without it; map-style >= 0.8x; "
              "loader within 1.25x of the decode floor (loader/floor >= 0.8)")
        torch.set_num_threads(1)


def frame_rate(loader) -> float:
    start, n = time.perf_counter(), 0
    for inputs, _, _ in loader:
        n += len(inputs["img"])
    return n / (time.perf_counter() - start)


def wildhands_rates(out: Path, args) -> None:
    """WildHands frames per second: the letterbox and both crops of every frame."""
    from torch.utils.data import DataLoader, Dataset

    import handdata
    from handdata.loaders.crops import decode_scale
    from handdata.loaders.torch import FrameStream, StreamLoader
    from handdata.loaders.wildhands import WildHandsFrames, WildHandsTransform

    frames = {f: WildHandsFrames(out, fidelity=f) for f in ("official", "sharp")}
    ds = handdata.open(out, decode=False)
    root = Path(ds.metadata.source.root)
    jobs = []  # (loose file, the letterbox's and the crops' image -> 224 px affines), from the sharp samples
    for i in range(len(ds)):
        inputs, _, meta = frames["sharp"][i]
        row = ds[i]
        w, h = row["image_width"], row["image_height"]
        side = max(w, h)
        letterbox = np.array([[224 / side, 0, 112 - 112 * w / side], [0, 224 / side, 112 - 112 * h / side]])
        boxes = [inputs[f"{s}_bbox"].astype(float) for s in ("r", "l")]
        jobs.append((root / row["image"]["path"], letterbox, boxes, side))
    for path, *_ in jobs:
        path.read_bytes()

    class Loose(Dataset):  # the official classes' loading (common/data_utils.py), on the loose file
        def __len__(self):
            return len(jobs)

        def __getitem__(self, i):
            path, letterbox, boxes, side = jobs[i]
            image = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB).astype(np.float32)  # read_img
            patch = cv2.warpAffine(cv2.GaussianBlur(image, (5, 5), 8.0), letterbox.astype(np.float32), (224, 224),
                                   flags=cv2.INTER_CUBIC) / 255  # rgb_processing
            out_images = [patch]
            for x0, y0, x1, y1 in boxes:  # crop_and_pad, from the 224 px image
                s = 224 / max(x1 - x0, 1)
                m = np.array([[s, 0, -x0 * s], [0, s, -y0 * s]], np.float32)
                out_images.append(cv2.warpAffine(patch, m, (224, 224), flags=cv2.INTER_CUBIC))
            return {"img": np.stack(out_images)}, {}, {}

    class Bare(Dataset):  # the least a loose-file loader does: decode all of it, three warps
        def __len__(self):
            return len(jobs)

        def __getitem__(self, i):
            path, letterbox, boxes, side = jobs[i]
            image = cv2.imread(str(path))
            out_images = [cv2.warpAffine(image, letterbox, (224, 224))]
            for x0, y0, x1, y1 in boxes:  # the crop box in 224 px -> the image
                s = 224 / max(x1 - x0, 1) * 224 / side
                offset = np.array([x0, y0]) * side / 224 - (side - np.array(image.shape[1::-1])) / 2
                m = np.array([[s, 0, -offset[0] * s], [0, s, -offset[1] * s]])
                out_images.append(cv2.warpAffine(image, m, (224, 224)))
            return {"img": np.stack(out_images)}, {}, {}

    blobs, scales = [], []  # each frame's bytes, and the JPEG reduction the sharp fidelity decodes it at
    for i in range(len(ds)):
        path, letterbox, boxes, side = jobs[i]
        blobs.append(np.frombuffer(ds[i]["image"]["bytes"], np.uint8))
        scales.append(min([decode_scale(side)] + [decode_scale((b[2] - b[0]) * side / 224) for b in boxes]))
    flags = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
             8: cv2.IMREAD_REDUCED_COLOR_8}

    class Decodes(Dataset):  # the floor: each frame's one decode (official: at full size; sharp: reduced), in the
        def __init__(self, full: bool):  # same DataLoader and workers, nothing else made or sent back
            self.full = full

        def __len__(self):
            return len(blobs)

        def __getitem__(self, i):
            cv2.imdecode(blobs[i], cv2.IMREAD_COLOR if self.full else flags[scales[i]])
            return {"img": np.zeros(1, np.uint8)}, {}, {}

    print(f"\nWildHands frames (letterbox + 2 crops), {len(ds)} frames; medians of {args.repeat} interleaved runs; "
          f"{load()}")
    for workers in (2,) if args.small else (1, 2):
        kw = {"batch_size": args.batch_size, "num_workers": workers}
        makers = {"baseline": lambda: DataLoader(Loose(), shuffle=True, **kw),
                  "bare loose (no blur)": lambda: DataLoader(Bare(), shuffle=True, **kw),
                  "floor sharp": lambda: DataLoader(Decodes(full=False), shuffle=True, **kw),
                  "floor official": lambda: DataLoader(Decodes(full=True), shuffle=True, **kw)}
        for fidelity in ("sharp", "official"):
            makers[f"map {fidelity}"] = lambda f=fidelity: DataLoader(frames[f], shuffle=True, **kw)
            makers[f"stream {fidelity}"] = lambda f=fidelity: StreamLoader(FrameStream(
                out, items="frames", batch_size=args.batch_size, transform=WildHandsTransform(fidelity=f)),
                num_workers=workers)
        if args.small:
            makers = {k: v for k, v in makers.items() if k.startswith(("floor", "stream"))}
        runs = {name: [] for name in makers}
        for _ in range(args.repeat):
            for name, make in makers.items():
                runs[name].append(frame_rate(make()))
        figures = {name: median(values) for name, values in runs.items()}
        base = figures.pop("baseline", None)
        print(f"{workers} worker(s)" + (f": baseline (WildHands' loading of the loose file) {base:.0f} frames/s"
                                        if base else ""))
        for name, value in figures.items():
            print(f"  {name:<20} {value:7.0f} frames/s" + (f"  {value / base:5.2f}x baseline" if base else ""))
        if workers == 2:
            for fidelity in ("sharp", "official"):
                for kind in ("stream", "map"):
                    if f"{kind} {fidelity}" in figures:
                        ratio(f"loader {kind} {fidelity} / its decode floor ({workers} workers, {len(ds)} frames)",
                              figures[f"{kind} {fidelity}"] / figures[f"floor {fidelity}"], 0.8)
    print("targets: stream sharp >= 1.5x baseline; each fidelity >= 0.8 of its decode floor with 2 workers")


if __name__ == "__main__":
    main()
