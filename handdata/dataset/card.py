"""OUT/README.md: the dataset card. Its YAML header makes `datasets.load_dataset(OUT)` read the folder as it is.

The card says what the folder holds (source, options, counts, layers), the column contract, and the licence of
the source dataset, which the shards inherit: they hold its images and labels.
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

from handdata.core.schema import frame_schema

GENERIC_LICENSE = "the source dataset's own licence applies to these shards: they hold its images and labels"


def card_text(manifest: dict, converter: ModuleType | None = None) -> str:
    source = manifest["source"]
    split = (source.get("options") or {}).get("split") or "train"
    counts = manifest["counts"]
    layers = manifest.get("layers", {})
    configs = [f"- config_name: default\n  data_files:\n  - split: {split}\n    path: shards/*.parquet"]
    configs += [f"- config_name: {name}\n  data_files:\n  - split: {split}\n    path: labels/{name}/*.parquet"
                for name in sorted(layers)]
    license_note = getattr(converter, "LICENSE", GENERIC_LICENSE)
    options = ", ".join(f"{k}={v}" for k, v in (source.get("options") or {}).items() if v not in (None, [], ()))
    hands = "\n".join(f"| {side} | {counts[side]['valid']} | {counts[side]['with_3d']} | {counts[side]['with_mask']} |"
                      for side in ("right", "left"))
    skipped = "\n".join(f"- {reason}: {n}" for reason, n in counts.get("skipped", {}).items()) or "- none"
    columns = "\n".join(f"| `{name}` | {frame_schema().docs[name]} |" for name in frame_schema().names)
    return f"""---
license: other
tags:
- hand-pose
- egocentric
- handdata
configs:
{chr(10).join(configs)}
---

# {source['dataset']} ({split}) as handdata shards

Written by handdata {manifest['handdata_version']} (schema version {manifest['schema_version']}, joint order
`{manifest['joint_convention']}`) from `{source['root']}`; options: {options or 'defaults'}; images: {source['images']}.

```python
import handdata
ds = handdata.open("path/to/this/folder")   # or: datasets.load_dataset("path/to/this/folder")
```

## Counts

{counts['frames']} frames in {len(manifest['shards'])} shard files; label layers: {', '.join(sorted(layers)) or 'none'};
errors recorded: {len(manifest['errors'])}.

| side | valid | with 3D | with mask |
|---|---|---|---|
{hands}

Left out, by reason:
{skipped}

## Licence

{license_note}

## Columns

One row per stored image, both hands as columns (`schemas/frame.json`, version {manifest['schema_version']}):

| column | meaning |
|---|---|
{columns}
"""


def write_card(out, manifest: dict, converter: ModuleType | None = None) -> None:
    """Write OUT/README.md atomically (it is rewritten with the manifest, e.g. when a layer is added); `out` is a
    folder or a handdata.dataset.store Store."""
    from handdata.dataset.store import LocalStore

    store = out if hasattr(out, "write_atomic") else LocalStore(Path(out))
    store.write_atomic("README.md", card_text(manifest, converter).encode())
