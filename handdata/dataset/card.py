"""OUT/README.md: the dataset card. Its YAML header makes `datasets.load_dataset(OUT)` read the folder as it is.

The card says what the folder holds (source, options, counts, layers), the column contract, and the licence of
the source dataset, which the shards inherit: they hold its images and labels.
"""

from __future__ import annotations

from pathlib import Path

from handdata.core.schema import frame_schema
from handdata.dataset.layout import CARD
from handdata.dataset.manifest import Manifest

GENERIC_LICENSE = "the source dataset's own licence applies to these shards: they hold its images and labels"
_LICENCE_START, _LICENCE_END = "\n## Licence\n\n", "\n\n## Columns\n"
_CARD_BYTES = 1 << 20  # a card read back for its licence: far above what card_text writes


def card_text(manifest: Manifest | dict, license_note: str = GENERIC_LICENSE) -> str:
    manifest = Manifest(manifest)
    source, counts, layers = manifest.source, manifest.counts, manifest.layer_names
    split = source.split or "train"
    configs = [f"- config_name: default\n  data_files:\n  - split: {split}\n    path: shards/*.parquet"]
    configs += [f"- config_name: {name}\n  data_files:\n  - split: {split}\n    path: labels/{name}/*.parquet"
                for name in sorted(layers)]
    options = ", ".join(f"{k}={v}" for k, v in source.options.items() if v not in (None, [], ()))
    hands = "\n".join(f"| {side} | {c.valid} | {c.with_3d} | {c.with_mask} |"
                      for side, c in (("right", counts.right), ("left", counts.left)))
    skipped = "\n".join(f"- {reason}: {n}" for reason, n in counts.skipped.items()) or "- none"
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

# {source.dataset} ({split}) as handdata shards

Written by handdata {manifest.handdata_version} (schema version {manifest.schema_version}, joint order
`{manifest.joint_convention}`) from `{source.root}`; options: {options or 'defaults'}; images: {source.images}.

```python
import handdata
ds = handdata.open("path/to/this/folder")   # or: datasets.load_dataset("path/to/this/folder")
```

## Counts

{counts.frames} frames in {len(manifest.shards)} shard files; label layers: {', '.join(sorted(layers)) or 'none'};
errors recorded: {len(manifest.errors)}.

| side | valid | with 3D | with mask |
|---|---|---|---|
{hands}

Left out, by reason:
{skipped}

## Licence

{license_note}

## Columns

One row per stored image, both hands as columns (`schemas/frame.json`, version {manifest.schema_version}):

| column | meaning |
|---|---|
{columns}
"""


def write_card(out, manifest: Manifest | dict, license_note: str | None = None) -> None:
    """Write OUT/README.md atomically (it is rewritten with the manifest, e.g. when a layer is added); `out` is a
    folder or a handdata.dataset.store Store. `license_note`: the source's terms (its converter's LICENSE); None
    keeps those of the card already there (a stage that adds a layer does not know the source's converter)."""
    from handdata.dataset.store import LocalStore

    store = out if hasattr(out, "write_atomic") else LocalStore(Path(out))
    note = license_note if license_note is not None else card_license(store)
    store.write_atomic(CARD, card_text(manifest, note).encode())


def card_license(store) -> str:
    """The licence section of the card in `store`, as card_text wrote it; GENERIC_LICENSE where there is no card
    of ours (absent, a symbolic link, too large, or without the section)."""
    size = store.size(CARD)
    if size is None or size > _CARD_BYTES or store.is_link(CARD):
        return GENERIC_LICENSE
    text = (store.read_bytes(CARD) or b"").decode("utf-8", errors="replace")
    start = text.find(_LICENCE_START)
    end = text.find(_LICENCE_END, start + len(_LICENCE_START)) if start >= 0 else -1
    return text[start + len(_LICENCE_START):end] if end >= 0 else GENERIC_LICENSE
