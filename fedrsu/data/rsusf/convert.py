"""Converting a released RSU-SF tree into fedrsu shards (``python -m fedrsu.data convert``).

For each client and split (catalogue order) the sample files are parsed with the restricted
unpickler and validated (:mod:`fedrsu.data.rsusf.sample`); valid pairs go to
``<dst>/<dataset>/<client>/<split>.parquet``, every other file to the report with its reason.

Resumable: files are converted in chunks of :data:`CHUNK` into ``<dst>/.staging/...``; a chunk
is done once its manifest (``part-NNNNN.json``, the file names and skips it covers) exists, so an
interrupted run continues where it stopped. A finished shard records a digest of its source
listing (names, sizes, mtimes); a re-run skips it while the listing is unchanged.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fedrsu.data.optical_flow import DEFAULT_ALPHA
from fedrsu.data.rsusf.layout import SplitSource, discover
from fedrsu.data.progress import Progress
from fedrsu.data.rsusf.safe_npy import UnsafeFileError
from fedrsu.data.rsusf.sample import SampleError, parse_sample
from fedrsu.data.shards import merge_shards, read_shard_schema, shard_path, write_shard

CHUNK = 64
SAMPLE_SUFFIXES = (".npy",)
REPORT_NAME = "convert_report.json"


@dataclass
class SplitReport:
    client_id: str
    split: str
    source: str
    status: str = "converted"  # converted | up to date | empty
    pairs: int = 0
    skipped: list[tuple[str, str]] = field(default_factory=list)


@dataclass
class ConvertReport:
    src: str
    dst: str
    splits: list[SplitReport] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # layout-level skips

    def all_skipped(self) -> list[tuple[str, str]]:
        return self.skipped + [s for r in self.splits for s in r.skipped]

    def to_json(self) -> dict[str, Any]:
        return {"src": self.src, "dst": self.dst,
                "splits": [{"client": r.client_id, "split": r.split, "source": r.source, "status": r.status,
                            "pairs": r.pairs, "skipped": [{"path": p, "reason": why} for p, why in r.skipped]}
                           for r in self.splits],
                "skipped": [{"path": p, "reason": why} for p, why in self.skipped]}


def _listing_digest(files: list[Path]) -> str:
    h = hashlib.sha256()
    for f in files:
        st = f.stat()
        h.update(f"{f.name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def _write_json(path: Path, data: Any) -> None:
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".json", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=1)
    os.replace(tmp, path)


def _up_to_date(out: Path, digest: str) -> dict[str, Any] | None:
    if not out.exists():
        return None
    try:
        _, _, meta = read_shard_schema(out)
    except ValueError:
        return None
    return meta if meta.get("source_digest") == digest else None


def _convert_chunk(source: SplitSource, files: list[Path], part: Path, alpha: float) -> dict[str, Any]:
    pairs, skipped = [], []
    for f in files:
        if f.suffix not in SAMPLE_SUFFIXES:
            skipped.append((str(f), f"not a sample file (expected {', '.join(SAMPLE_SUFFIXES)})"))
            continue
        try:
            pairs.append(parse_sample(f, source.split, camera=source.camera, alpha=alpha))
        except (SampleError, UnsafeFileError) as exc:
            skipped.append((str(f), exc.reason))
    if pairs:
        write_shard(part.with_suffix(".parquet"), pairs, client=source.client_id, split=source.split)
    manifest = {"files": [f.name for f in files], "pairs": len(pairs), "skipped": skipped}
    _write_json(part.with_suffix(".json"), manifest)
    return manifest


def _load_manifest(part: Path, names: list[str]) -> dict[str, Any] | None:
    try:
        manifest = json.loads(part.with_suffix(".json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if manifest.get("files") != names or (manifest.get("pairs") and not part.with_suffix(".parquet").exists()):
        return None
    return manifest


def convert_split(source: SplitSource, dst: Path, alpha: float, progress: bool = True) -> SplitReport:
    files = source.files()
    report = SplitReport(source.client_id, source.split, str(source.directory))
    out = shard_path(dst, source.client_id, source.split)
    digest = _listing_digest(files)
    done = _up_to_date(out, digest)
    if done is not None:
        report.status, report.pairs = "up to date", int(done.get("pairs", 0))
        report.skipped = [tuple(s) for s in done.get("skipped", [])]
        return report
    staging = dst / ".staging" / source.client_id / source.split
    staging.mkdir(parents=True, exist_ok=True)
    parts: list[Path] = []
    label = f"{source.client_id} {source.directory.name}"
    bar = Progress(len(files), label) if progress else None
    with bar if bar is not None else contextlib.nullcontext():
        for i in range(0, len(files), CHUNK):
            chunk = files[i:i + CHUNK]
            part = staging / f"part-{i // CHUNK:05d}"
            manifest = _load_manifest(part, [f.name for f in chunk]) or _convert_chunk(source, chunk, part, alpha)
            report.pairs += manifest["pairs"]
            report.skipped.extend(tuple(s) for s in manifest["skipped"])
            if manifest["pairs"]:
                parts.append(part.with_suffix(".parquet"))
            if bar is not None:
                bar.advance(len(chunk))
    if not parts:
        report.status = "empty"
    else:
        meta = {"source": "rsu-sf", "source_dir": str(source.directory), "source_digest": digest,
                "pairs": report.pairs, "skipped": [list(s) for s in report.skipped], "camera": source.camera,
                "static_prob_alpha": alpha if source.camera else None}
        merge_shards(parts, out, client=source.client_id, split=source.split, meta=meta)
    shutil.rmtree(staging, ignore_errors=True)
    return report


def convert(src: str | Path, dst: str | Path, *, dataset: str | None = None, camera: str = "prefer",
            alpha: float = DEFAULT_ALPHA, progress: bool = True) -> ConvertReport:
    """Convert every client/split found under ``src``; write ``<dst>/convert_report.json``."""
    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    layout = discover(src, dataset=dataset, camera=camera)
    report = ConvertReport(str(src), str(dst), skipped=list(layout.skipped))
    for source in layout.sources:
        report.splits.append(convert_split(source, dst, alpha, progress))
    staging = dst / ".staging"
    if staging.exists() and not any(staging.rglob("*.json")):
        shutil.rmtree(staging, ignore_errors=True)
    _write_json(dst / REPORT_NAME, report.to_json())
    return report


def format_report(report: ConvertReport, max_per_reason: int = 50) -> str:
    """A readable summary: one line per split, then every skipped file grouped by reason."""
    lines = [f"{'client':24s} {'split':6s} {'pairs':>7s} {'skipped':>8s}  status"]
    for r in report.splits:
        lines.append(f"{r.client_id:24s} {r.split:6s} {r.pairs:7d} {len(r.skipped):8d}  {r.status}")
    skipped = report.all_skipped()
    lines.append(f"{sum(r.pairs for r in report.splits)} pairs converted, {len(skipped)} entries skipped")
    by_reason: dict[str, list[str]] = {}
    for path, why in skipped:
        by_reason.setdefault(why, []).append(path)
    for why, paths in by_reason.items():
        lines.append(f"skipped ({len(paths)}): {why}")
        lines.extend(f"  {p}" for p in paths[:max_per_reason])
        if len(paths) > max_per_reason:
            lines.append(f"  ... {len(paths) - max_per_reason} more, see {Path(report.dst) / REPORT_NAME}")
    return "\n".join(lines)
