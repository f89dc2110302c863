"""Finding the clients and splits of a released RSU-SF tree.

The release holds one directory per base dataset (``Dair-V2X``, ``LUMPI``, ``IPS300+``,
``Campus``; the vehicle clients in their own directory) with ``<client>/<split>/*.npy`` under
each (reference README and ``datasets/scene_flow.py``). Clients and their order are those of
:mod:`fedrsu.catalog`. Splits: ``train``, ``val``, ``test``, and ``train_cam`` (training
samples with camera data), which supersedes ``train`` unless cameras are ignored. ``val_cam`` /
``test_cam`` are not used (the reference never loads them correctly) and are reported.
Everything that is not used is returned as a skip with its reason.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from fedrsu.catalog import CLIENTS

DATASET_ALIASES = {
    "dairv2x": "dair_v2x", "dair": "dair_v2x",
    "lumpi": "lumpi",
    "ips300": "ips300", "ips300plus": "ips300", "ips": "ips300",
    "campus": "campus", "fedbev": "campus",
    "vehicle": "vehicle", "dairv2xvehicle": "vehicle", "dairv2xv": "vehicle", "vehicleside": "vehicle",
}
SPLIT_DIRS = {"train": ("train", False), "train_cam": ("train", True), "val": ("val", False), "test": ("test", False)}
CAMERA_MODES = ("prefer", "ignore")  # train_cam replaces train | train_cam is skipped
UNUSED_SPLITS = {"val_cam": "camera evaluation split: not used (evaluation reads the plain 'val' split)",
                 "test_cam": "camera evaluation split: not used (evaluation reads the plain 'test' split)"}


def dataset_of(dirname: str) -> str | None:
    key = re.sub(r"[^a-z0-9]", "", dirname.lower().replace("+", "plus"))
    return DATASET_ALIASES.get(key)


@dataclass(frozen=True)
class SplitSource:
    client_id: str
    split: str  # shard split: train | val | test
    directory: Path
    camera: bool  # a *_cam directory

    def files(self) -> list[Path]:
        return sorted(p for p in self.directory.iterdir() if p.is_file())


@dataclass
class Layout:
    sources: list[SplitSource] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (path, reason)


def discover(src: str | Path, dataset: str | None = None, camera: str = "prefer") -> Layout:
    """Sources in catalogue order. ``dataset`` says ``src`` is one dataset's root (its client dirs);
    ``camera`` is ``prefer`` (train_cam replaces train) or ``ignore`` (train_cam is skipped)."""
    src = Path(src)
    if not src.is_dir():
        raise FileNotFoundError(f"--src '{src}' is not a directory")
    if camera not in CAMERA_MODES:
        raise ValueError(f"camera must be one of {', '.join(CAMERA_MODES)}, got '{camera}'")
    layout = Layout()
    roots: dict[str, Path] = {}
    if dataset is not None:
        known = sorted({c.dataset for c in CLIENTS})
        if dataset not in known:
            raise ValueError(f"unknown dataset '{dataset}'; known: {', '.join(known)}")
        roots[dataset] = src
    else:
        for entry in sorted(src.iterdir()):
            ds = dataset_of(entry.name) if entry.is_dir() else None
            if ds is None:
                layout.skipped.append((str(entry), "not a known RSU-SF dataset directory"))
            elif ds in roots:
                layout.skipped.append((str(entry), f"second directory for dataset '{ds}' (using {roots[ds]})"))
            else:
                roots[ds] = entry
    for ds, root in roots.items():
        names = {c.name for c in CLIENTS if c.dataset == ds}
        for entry in sorted(root.iterdir()):
            if entry.name not in names:
                layout.skipped.append((str(entry), f"not a client of '{ds}' (known: {', '.join(sorted(names))})"))
    for info in CLIENTS:
        root = roots.get(info.dataset)
        client_dir = root / info.name if root is not None else None
        if client_dir is None or not client_dir.is_dir():
            continue
        found: dict[str, SplitSource] = {}
        for entry in sorted(client_dir.iterdir()):
            if entry.name in UNUSED_SPLITS:
                layout.skipped.append((str(entry), UNUSED_SPLITS[entry.name]))
                continue
            if entry.name not in SPLIT_DIRS or not entry.is_dir():
                layout.skipped.append((str(entry), f"not a split directory (expected {', '.join(SPLIT_DIRS)})"))
                continue
            split, is_cam = SPLIT_DIRS[entry.name]
            if is_cam and camera == "ignore":
                layout.skipped.append((str(entry), "camera split ignored (--camera ignore)"))
                continue
            source = SplitSource(info.client_id, split, entry, is_cam)
            other = found.get(split)
            if other is None:
                found[split] = source
            else:  # train and train_cam both present: the camera one wins
                keep, drop = (source, other) if is_cam else (other, source)
                found[split] = keep
                layout.skipped.append((str(drop.directory), f"superseded by {keep.directory.name}"))
        layout.sources.extend(found[s] for s in ("train", "val", "test") if s in found)
    return layout
