"""Converting a released RSU-SF tree into fedrsu shards (``python -m fedrsu.data convert``).

For each client and split (catalogue order) the sample files are parsed with the restricted
unpickler and validated (:mod:`fedrsu.data.rsusf.sample`); valid pairs go to
``<dst>/<dataset>/<client>/<split>.parquet``, every other file to the report with its reason.

Options are checked (:func:`check_options`, :func:`check_paths`) before anything is written.

Resumable and incremental. A split's files (sorted by name) are converted in chunks of
:data:`CHUNK`. Each chunk has a record: its sources (name, size, ``mtime_ns`` and a blake2b
digest of the content), the conversion options (:class:`Options`), the source directory, the
chunk size, :data:`CONVERTER_VERSION`, its pair count and its skips. While a split is being
converted the record is ``<dst>/.staging/<client>/<split>/part-NNNNN.json``, written after the
chunk's part shard (both temp file + rename), so a killed run leaves no part that a later run
accepts; the finished shard carries every chunk's record in its metadata (``chunks``) and a
``source_digest`` over all of them. A rerun keeps a chunk only while its record is current:

* a source whose size changed, or whose mtime changed and whose content digest differs, is
  changed; a file touched with the same content (mtime only) is re-hashed, kept, and its
  record refreshed; a file rewritten with the same size and mtime is taken as unchanged
  unless ``rehash`` (``--rehash``) digests every file;
* a changed option, source directory, chunk size or converter version redoes every chunk;
* a shard or part that is unreadable or disagrees with its record is rewritten, never trusted.

Current chunks come from the finished chunks of an interrupted run or from the previous shard
(not re-parsed). A skip, e.g. a corrupt pickle, holds only while that file is unchanged. A split
left with no valid pair loses its old shard, and a converter shard whose source under ``src`` is
gone or no longer selected (e.g. ``--camera ignore``) is deleted, so ``dst`` holds current shards
only. Every decision is one line of :attr:`SplitReport.actions` (``redo chunk 3: source
000192.npy changed (size 4096 -> 526537)``, ``skip chunk 2: current``) in the report, in
``convert_report.json`` and, with progress, on stderr as it happens. One conversion at a time
writes to a ``dst`` (``<dst>/.convert.lock``).
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import math
import numbers
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from fedrsu.catalog import CLIENTS
from fedrsu.data.optical_flow import DEFAULT_ALPHA
from fedrsu.data.digests import content_digest, record_digest
from fedrsu.data.progress import Progress
from fedrsu.data.rsusf.layout import CAMERA_MODES, Layout, SplitSource, discover
from fedrsu.data.rsusf.safe_npy import UnsafeFileError
from fedrsu.data.rsusf.sample import SampleError, parse_sample
from fedrsu.data.shards import merge_shards, read_shard, read_shard_schema, shard_path, write_shard

CONVERTER_VERSION = 3  # bump whenever the same sources and options would convert differently (3: shard schema 2)
CHUNK = 64
SAMPLE_SUFFIXES = (".npy",)
REPORT_NAME = "convert_report.json"
LOCK_NAME = ".convert.lock"
STAGING = ".staging"
TMP_PREFIX = ".tmp-"  # the temp files of the shard writer and of _write_json

OnChunk = Callable[[SplitSource, int, dict[str, Any]], None]


class ConvertOptionError(ValueError):
    """A conversion option or path is invalid; raised before anything is written."""

    def __init__(self, option: str, message: str):
        self.option = option
        super().__init__(f"--{option} {message}")


@dataclass(frozen=True)
class Options:
    """The options that shape the shards; changing one redoes every chunk."""

    alpha: float = DEFAULT_ALPHA
    camera: str = "prefer"

    def to_json(self) -> dict[str, Any]:
        return {"alpha": self.alpha, "camera": self.camera}


def check_options(alpha: Any = DEFAULT_ALPHA, camera: Any = "prefer", dataset: Any = None) -> Options:
    """Validate the options; raise :class:`ConvertOptionError` naming the option and the fix."""
    if isinstance(alpha, bool) or not isinstance(alpha, numbers.Real):
        raise ConvertOptionError("alpha", f"{alpha!r}: not a number; give a finite number > 0 "
                                          f"(default {DEFAULT_ALPHA})")
    if not math.isfinite(alpha) or alpha <= 0:
        raise ConvertOptionError("alpha", f"{float(alpha)}: must be a finite number > 0 so that the static "
                                          f"probability exp(-alpha*|flow|) lies in (0, 1]; default {DEFAULT_ALPHA}")
    if camera not in CAMERA_MODES:
        raise ConvertOptionError("camera", f"{camera!r}: must be one of {', '.join(CAMERA_MODES)}")
    known = sorted({c.dataset for c in CLIENTS})
    if dataset is not None and dataset not in known:
        raise ConvertOptionError("dataset", f"{dataset!r}: unknown dataset; known: {', '.join(known)}")
    return Options(alpha=float(alpha), camera=camera)


def check_paths(src: str | Path, dst: str | Path) -> tuple[Path, Path]:
    """``src`` must be a directory; ``dst`` a directory (or creatable) outside ``src``."""
    src, dst = Path(src), Path(dst)
    if not src.is_dir():
        what = "does not exist" if not src.exists() else "is not a directory"
        raise ConvertOptionError("src", f"'{src}' {what}; give the RSU-SF root (Dair-V2X/, LUMPI/, ...) "
                                        "or, with --dataset, one dataset's directory")
    if dst.exists() and not dst.is_dir():
        raise ConvertOptionError("dst", f"'{dst}' exists and is not a directory; give a directory "
                                        "(it is created if missing)")
    existing = next(p for p in (dst.absolute(), *dst.absolute().parents) if p.exists())
    if not existing.is_dir():
        raise ConvertOptionError("dst", f"'{dst}' cannot be created: '{existing}' is a file; give another directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ConvertOptionError("dst", f"'{dst}' cannot be written ('{existing}' is not writable); "
                                        "give a writable directory")
    rsrc, rdst = src.resolve(), dst.resolve()
    if rdst == rsrc or rsrc in rdst.parents:
        raise ConvertOptionError("dst", f"'{dst}' is inside --src '{src}'; write the shards outside the source tree")
    return src, dst


@dataclass
class SplitReport:
    client_id: str
    split: str
    source: str
    status: str = "converted"  # converted | up to date | empty
    pairs: int = 0
    skipped: list[tuple[str, str]] = field(default_factory=list)
    actions: list[str] = field(default_factory=list)  # what was redone / resumed / kept, and why


@dataclass
class ConvertReport:
    src: str
    dst: str
    splits: list[SplitReport] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # layout-level skips
    options: dict[str, Any] = field(default_factory=dict)
    removed: list[tuple[str, str]] = field(default_factory=list)  # stale shards deleted, with the reason

    def all_skipped(self) -> list[tuple[str, str]]:
        return self.skipped + [s for r in self.splits for s in r.skipped]

    def actions(self) -> list[str]:
        return ([f"{r.client_id} {r.split}: {a}" for r in self.splits for a in r.actions]
                + [f"removed {p}: {why}" for p, why in self.removed])

    def to_json(self) -> dict[str, Any]:
        return {"src": self.src, "dst": self.dst, "converter_version": CONVERTER_VERSION, "options": self.options,
                "splits": [{"client": r.client_id, "split": r.split, "source": r.source, "status": r.status,
                            "pairs": r.pairs, "actions": r.actions,
                            "skipped": [{"path": p, "reason": why} for p, why in r.skipped]}
                           for r in self.splits],
                "skipped": [{"path": p, "reason": why} for p, why in self.skipped],
                "removed": [{"path": p, "reason": why} for p, why in self.removed]}


# --- records: sources, identity, digests ---------------------------------------------------

def _fingerprint(path: Path) -> list[Any]:
    """``[name, size, mtime_ns, digest]``; stat first, so a write during the conversion shows later."""
    try:
        st = path.stat()
    except OSError:
        return [path.name, -1, -1, None]
    return [path.name, st.st_size, st.st_mtime_ns, content_digest(path)]


def _names(names: list[str], limit: int = 3) -> str:
    more = f" and {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def _compare(recorded: Any, files: list[Path], rehash: bool) -> tuple[str | None, list[list[Any]], list[str]]:
    """(why the recorded chunk is stale or None, the current source records, names touched with same content)."""
    names = [f.name for f in files]
    if not isinstance(recorded, list) or not all(isinstance(r, list) and len(r) == 4 for r in recorded):
        return "its record lists no sources", [], []
    old_names = [r[0] for r in recorded]
    if old_names != names:
        old_set, new_set = set(old_names), set(names)
        added = [n for n in names if n not in old_set]
        removed = [n for n in old_names if n not in new_set]
        parts = ([f"added {_names(added)}"] if added else []) + ([f"removed {_names(removed)}"] if removed else [])
        return f"files differ ({'; '.join(parts) or 'order'})", [], []
    current, touched = [], []
    for f, (name, size, mtime_ns, digest) in zip(files, recorded):
        try:
            st = f.stat()
        except OSError as exc:
            return f"source {name} cannot be read ({exc.strerror})", [], []
        if digest is None:
            return f"source {name} could not be read last time", [], []
        if st.st_size != size:
            return f"source {name} changed (size {size} -> {st.st_size})", [], []
        if st.st_mtime_ns != mtime_ns or rehash:
            if content_digest(f) != digest:
                return f"source {name} changed (content)", [], []
            if st.st_mtime_ns != mtime_ns:
                touched.append(name)
        current.append([name, st.st_size, st.st_mtime_ns, digest])
    return None, current, touched


def _identity(options: Options, source: SplitSource, chunk: int) -> dict[str, Any]:
    return {"converter_version": CONVERTER_VERSION, "options": options.to_json(),
            "source_dir": str(source.directory.resolve()), "chunk_size": chunk}


def _identity_change(record: dict[str, Any], ident: dict[str, Any]) -> str | None:
    """Why a record made under other options / converter / directory / chunking is stale, or None."""
    old_version = record.get("converter_version")
    if old_version != CONVERTER_VERSION:
        return f"converter version changed {old_version if old_version is not None else 'unknown'} -> {CONVERTER_VERSION}"
    why = []
    old_options = record.get("options") if isinstance(record.get("options"), dict) else {}
    for key, new in ident["options"].items():
        if old_options.get(key) != new:
            why.append(f"option {key} changed {old_options.get(key, 'unset')} -> {new}")
    if record.get("source_dir") != ident["source_dir"]:
        why.append(f"source directory changed {record.get('source_dir')} -> {ident['source_dir']}")
    if record.get("chunk_size") != ident["chunk_size"]:
        why.append(f"chunk size changed {record.get('chunk_size')} -> {ident['chunk_size']}")
    return "; ".join(why) or None


def _source_digest(ident: dict[str, Any], chunks: list[dict[str, Any]]) -> str:
    """One digest over the converter version, the options, the directory and every chunk's record."""
    return record_digest({**ident, "chunks": chunks})


def _write_json(path: Path, data: Any) -> None:
    fd, tmp = tempfile.mkstemp(prefix=TMP_PREFIX, suffix=".json", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _remove_temps(directory: Path) -> int:
    """Delete the temp files a killed writer left in ``directory``; return how many."""
    n = 0
    if directory.is_dir():
        for p in directory.iterdir():
            if p.name.startswith(TMP_PREFIX) and p.suffix in (".parquet", ".json") and p.is_file():
                p.unlink()
                n += 1
    return n


@contextlib.contextmanager
def _locked(dst: Path) -> Iterator[None]:
    """One conversion at a time per destination (released when the process ends, however it ends)."""
    with open(dst / LOCK_NAME, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConvertOptionError("dst", f"'{dst}' is being written by another conversion ({dst / LOCK_NAME} "
                                            "is locked); wait for it to finish or give another --dst") from None
        yield


# --- one chunk ------------------------------------------------------------------------------

def _convert_chunk(source: SplitSource, files: list[Path], part: Path, options: Options,
                   ident: dict[str, Any]) -> dict[str, Any]:
    """Parse ``files``; write the part shard, then its record (last)."""
    pairs, skipped, sources = [], [], []
    for f in files:
        sources.append(_fingerprint(f))
        if f.suffix not in SAMPLE_SUFFIXES:
            skipped.append([f.name, f"not a sample file (expected {', '.join(SAMPLE_SUFFIXES)})"])
            continue
        try:
            pairs.append(parse_sample(f, source.split, camera=source.camera, alpha=options.alpha))
        except (SampleError, UnsafeFileError) as exc:
            skipped.append([f.name, exc.reason])
    return _stage(part, ident, {"sources": sources, "pairs": len(pairs), "skipped": skipped}, pairs, source)


def _stage(part: Path, ident: dict[str, Any], chunk: dict[str, Any], pairs: list[Any], source: SplitSource) -> dict[str, Any]:
    """Write a chunk's part shard (if it has pairs), then its record with the part's digest."""
    parquet = part.with_suffix(".parquet")
    part.with_suffix(".json").unlink(missing_ok=True)  # the record goes last: never a record without its part
    if pairs:
        write_shard(parquet, pairs, client=source.client_id, split=source.split)
    else:
        parquet.unlink(missing_ok=True)
    manifest = {**ident, **chunk, "part_digest": content_digest(parquet) if pairs else None}
    _write_json(part.with_suffix(".json"), manifest)
    return manifest


def _staged(part: Path, ident: dict[str, Any], files: list[Path],
            rehash: bool) -> tuple[dict[str, Any] | None, list[str], str | None]:
    """A chunk an interrupted run finished: (record, touched names, None) if current, else (None, [], why not)."""
    try:
        manifest = json.loads(part.with_suffix(".json").read_text())
    except FileNotFoundError:
        return None, [], None
    except (OSError, ValueError) as exc:
        return None, [], f"its staged record is unreadable ({exc})"
    if not _well_formed(manifest):
        return None, [], "its staged record is incomplete"
    why = _identity_change(manifest, ident)
    if why is None:
        why, current, touched = _compare(manifest.get("sources"), files, rehash)
    if why is not None:
        return None, [], why
    if manifest.get("pairs"):
        parquet = part.with_suffix(".parquet")
        if content_digest(parquet) != manifest.get("part_digest"):
            return None, [], f"its staged part {parquet.name} is missing or differs from its record"
    manifest["sources"] = current
    return manifest, touched, None


def _well_formed(record: Any) -> bool:
    """A chunk record has a source list, a pair count and a skip list of (name, reason)."""
    return (isinstance(record, dict) and isinstance(record.get("sources"), list)
            and isinstance(record.get("pairs"), int) and record["pairs"] >= 0
            and isinstance(record.get("skipped"), list)
            and all(isinstance(s, list) and len(s) == 2 for s in record["skipped"]))


def _chunk_record(manifest: dict[str, Any]) -> dict[str, Any]:
    return {"sources": manifest["sources"], "pairs": int(manifest["pairs"]), "skipped": manifest["skipped"]}


# --- the previous shard ---------------------------------------------------------------------

def _previous(out: Path, ident: dict[str, Any]) -> tuple[dict[str, Any] | None, str]:
    """The previous shard's metadata if its identity is current, else (None, why not)."""
    if not out.exists():
        return None, "no shard yet"
    try:
        _, _, meta = read_shard_schema(out)
    except (ValueError, OSError) as exc:
        return None, f"the existing shard is unreadable ({exc})"
    if meta.get("source") != "rsu-sf":
        return None, "the existing shard was not written by the converter"
    why = _identity_change(meta, ident)
    if why is not None:
        return None, why
    chunks = meta.get("chunks")
    if (not isinstance(chunks, list) or not all(_well_formed(c) for c in chunks)
            or meta.get("source_digest") != _source_digest(ident, chunks)):
        return None, "the existing shard's record is incomplete or does not match its digest"
    return meta, ""


def _old_rows(out: Path, records: list[dict[str, Any]]) -> list[list[Any]]:
    """The previous shard's pairs per recorded chunk (read and validated); ValueError if they disagree."""
    shard = read_shard(out)
    if len(shard.pairs) != sum(int(r["pairs"]) for r in records):
        raise ValueError(f"it has {len(shard.pairs)} pairs, its record says {sum(int(r['pairs']) for r in records)}")
    rows, at = [], 0
    for k, r in enumerate(records):
        pairs = shard.pairs[at: at + int(r["pairs"])]
        at += int(r["pairs"])
        skipped = {name for name, _ in r["skipped"]}
        expected = [Path(s[0]).stem for s in r["sources"] if s[0] not in skipped]
        if [p.pair_id for p in pairs] != expected:
            raise ValueError(f"its pairs of chunk {k} are not those its record lists")
        rows.append(pairs)
    return rows


# --- one split ------------------------------------------------------------------------------

def _summarise(events: list[tuple[str, int, str]], n_chunks: int) -> list[str]:
    """``(verb, chunk, why)`` per chunk -> report lines, runs of equal (verb, why) folded."""
    if n_chunks > 1 and len({(v, w) for v, _, w in events}) == 1:
        verb, _, why = events[0]
        return [f"{verb} all {n_chunks} chunks: {why}"]
    lines: list[str] = []
    i = 0
    while i < len(events):
        j = i
        while j + 1 < len(events) and events[j + 1][0] == events[i][0] and events[j + 1][2] == events[i][2]:
            j += 1
        verb, first, why = events[i]
        last = events[j][1]
        lines.append(f"{verb} chunk {first}: {why}" if first == last else f"{verb} chunks {first}-{last}: {why}")
        i = j + 1
    return lines


@dataclass
class SplitJob:
    """One client/split to convert: its sources in chunks, where its shard and staging go, its identity
    (converter version, options, chunk size) and the previous shard's chunk records (if current)."""

    source: SplitSource
    options: Options
    chunks: list[list[Path]]
    out: Path
    staging: Path
    ident: dict[str, Any]
    old_records: list[dict[str, Any]]
    why_old: str  # why the previous shard cannot be reused as a whole ("" when it can)
    rehash: bool

    @property
    def label(self) -> str:
        return f"{self.source.client_id} {self.source.directory.name}"

    def part(self, k: int) -> Path:
        return self.staging / f"part-{k:05d}"


@dataclass
class ChunkDecision:
    """What happens to one chunk, decided before anything is written: ``resume`` its staged part (an
    interrupted run finished it), ``skip`` it (the previous shard has it, current) or ``convert`` it."""

    kind: str  # resume | skip | convert
    manifest: dict[str, Any] | None  # the chunk's record when resumed or skipped
    verb: str  # what the report says: resume | skip | convert | redo
    why: str
    touched: list[str] = field(default_factory=list)  # files whose mtime changed but whose content did not


def _split_job(source: SplitSource, dst: Path, options: Options, rehash: bool, chunk: int, report: SplitReport) -> SplitJob:
    files = source.files()
    out = shard_path(dst, source.client_id, source.split)
    staging = dst / STAGING / source.client_id / source.split
    ident = _identity(options, source, chunk)
    removed = _remove_temps(out.parent) + _remove_temps(staging)
    if removed:
        report.actions.append(f"removed {removed} temporary file{'s' if removed > 1 else ''} of an interrupted run")
    old, why_old = _previous(out, ident)
    return SplitJob(source, options, [files[i:i + chunk] for i in range(0, len(files), chunk)], out, staging, ident,
                    old["chunks"] if old is not None else [], "" if old is not None else why_old, rehash)


def _decide(job: SplitJob, k: int) -> ChunkDecision:
    """Chunk ``k``: resume its staged part, skip it (the previous shard's record is current) or convert it."""
    files_k = job.chunks[k]
    staged, touched, why_staged = _staged(job.part(k), job.ident, files_k, job.rehash)
    if staged is not None:
        return ChunkDecision("resume", staged, "resume", "finished by an interrupted run" + _touched_note(touched), touched)
    why = job.why_old
    if k < len(job.old_records):
        why, sources_now, touched = _compare(job.old_records[k].get("sources"), files_k, job.rehash)
        if why is None:
            return ChunkDecision("skip", {**job.old_records[k], "sources": sources_now}, "skip",
                                 "current" + _touched_note(touched), touched)
    elif not job.why_old:
        why = f"new files ({_names([f.name for f in files_k])})"
    why = why_staged or why
    return ChunkDecision("convert", None, "convert" if why == "no shard yet" else "redo", why)


def _old_rows_or_redo(job: SplitJob, plan: list[ChunkDecision]) -> list[list[Any]] | None:
    """The previous shard's pairs of the chunks to skip (copied over); if that shard fails its checks, its
    chunks are converted again instead (``plan`` changes) and None is returned."""
    current = len(job.chunks) == len(job.old_records) and all(d.kind == "skip" for d in plan)
    if current or not any(d.kind == "skip" for d in plan):
        return None
    try:
        return _old_rows(job.out, job.old_records)
    except (ValueError, OSError) as exc:
        why = f"the existing shard fails its checks ({exc})"
        for d in plan:
            if d.kind == "skip":
                d.kind, d.manifest, d.verb, d.why = "convert", None, "redo", why
        return None


def _report_plan(job: SplitJob, plan: list[ChunkDecision], report: SplitReport, progress: bool) -> None:
    report.actions += _summarise([(d.verb, k, d.why) for k, d in enumerate(plan)], len(job.chunks))
    if len(job.chunks) < len(job.old_records):
        gone = [s[0] for r in job.old_records[len(job.chunks):] for s in r["sources"]]
        dropped = list(range(len(job.chunks), len(job.old_records)))
        report.actions.append(f"drop chunk{'s' if len(dropped) > 1 else ''} {_ranges(dropped)}: "
                              f"files removed ({_names(gone)})")
    if progress:
        for line in report.actions:
            print(f"{job.label}: {line}", file=sys.stderr)


def _say(job: SplitJob, report: SplitReport, line: str, progress: bool) -> None:
    report.actions.append(line)
    if progress:
        print(f"{job.label}: {line}", file=sys.stderr)


def _keep_current(job: SplitJob, plan: list[ChunkDecision], report: SplitReport, progress: bool) -> SplitReport:
    """Nothing to convert: the shard is current (its recorded mtimes refreshed when files were touched)."""
    records = [_chunk_record(d.manifest) for d in plan]
    _fill(report, job.source, records)
    report.status = "up to date"
    touched = [name for d in plan for name in d.touched]
    if touched:  # refresh the recorded mtimes so the next run needs no re-hash
        merge_shards([job.out], job.out, client=job.source.client_id, split=job.source.split,
                     meta=_meta(job.source, job.options, job.ident, records, report))
        _say(job, report, f"refreshed the recorded mtimes of {_names(touched)} (content unchanged)", progress)
    return report


def _write_chunks(job: SplitJob, plan: list[ChunkDecision], old_rows: list[list[Any]] | None, progress: bool,
                  on_chunk: OnChunk | None) -> tuple[list[dict[str, Any]], list[Path]]:
    """Stage every chunk (convert it, copy the previous shard's pairs, or take the staged part as it is);
    the chunk records and the staged parts that hold pairs."""
    job.staging.mkdir(parents=True, exist_ok=True)
    records, parts = [], []
    bar = Progress(sum(len(c) for c in job.chunks), job.label) if progress else None
    with bar if bar is not None else contextlib.nullcontext():
        for k, (d, files_k) in enumerate(zip(plan, job.chunks)):
            part, manifest = job.part(k), d.manifest
            if d.kind == "convert":
                manifest = _convert_chunk(job.source, files_k, part, job.options, job.ident)
            elif d.kind == "skip":
                assert old_rows is not None and manifest is not None
                manifest = _stage(part, job.ident, _chunk_record(manifest), old_rows[k], job.source)
            assert manifest is not None
            records.append(_chunk_record(manifest))
            if manifest["pairs"]:
                parts.append(part.with_suffix(".parquet"))
            if on_chunk is not None:
                on_chunk(job.source, k, manifest)
            if bar is not None:
                bar.advance(len(files_k))
    return records, parts


def convert_split(source: SplitSource, dst: Path, options: Options, progress: bool = True, *,
                  rehash: bool = False, chunk: int = CHUNK, on_chunk: OnChunk | None = None) -> SplitReport:
    """Convert one client/split, reusing every chunk whose record is current (see the module doc): every
    chunk is decided before anything is written, then staged, then merged into the shard."""
    report = SplitReport(source.client_id, source.split, str(source.directory))
    job = _split_job(source, dst, options, rehash, chunk, report)
    plan = [_decide(job, k) for k in range(len(job.chunks))]
    old_rows = _old_rows_or_redo(job, plan)
    _report_plan(job, plan, report, progress)
    if job.chunks and len(job.chunks) == len(job.old_records) and all(d.kind == "skip" for d in plan):
        return _keep_current(job, plan, report, progress)
    records, parts = _write_chunks(job, plan, old_rows, progress, on_chunk)
    _fill(report, source, records)
    if not parts:
        report.status = "empty"
        if job.out.exists():
            job.out.unlink()
            _say(job, report, f"removed the previous shard {job.out}: no valid pairs left", progress)
    else:
        merge_shards(parts, job.out, client=source.client_id, split=source.split,
                     meta=_meta(source, options, job.ident, records, report))
    shutil.rmtree(job.staging, ignore_errors=True)
    return report


def _touched_note(touched: list[str]) -> str:
    return f" ({_names(touched)} touched, content unchanged)" if touched else ""


def _ranges(ks: list[int]) -> str:
    return f"{ks[0]}-{ks[-1]}" if len(ks) > 1 and ks == list(range(ks[0], ks[-1] + 1)) else ", ".join(map(str, ks))


def _fill(report: SplitReport, source: SplitSource, records: list[dict[str, Any]]) -> None:
    report.pairs = sum(r["pairs"] for r in records)
    report.skipped = [(str(source.directory / name), why) for r in records for name, why in r["skipped"]]


def _meta(source: SplitSource, options: Options, ident: dict[str, Any], records: list[dict[str, Any]],
          report: SplitReport) -> dict[str, Any]:
    return {"source": "rsu-sf", **ident, "source_digest": _source_digest(ident, records), "chunks": records,
            "pairs": report.pairs, "skipped": [list(s) for s in report.skipped], "camera": source.camera,
            "static_prob_alpha": options.alpha if source.camera else None}


def _remove_stale(src: Path, dst: Path, layout: Layout, report: ConvertReport) -> list[tuple[str, str]]:
    """Delete the converter's shards in ``dst`` whose source lies under ``src`` but was not converted
    now (directory gone, or not selected with these options): ``dst`` shows only current sources."""
    written = {shard_path(dst, r.client_id, r.split).resolve() for r in report.splits}
    why_not = {str(Path(p).resolve()): why for p, why in layout.skipped}
    root, removed = src.resolve(), []
    for path in sorted(dst.rglob("*.parquet")):
        if STAGING in path.relative_to(dst).parts or path.name.startswith(TMP_PREFIX) or path.resolve() in written:
            continue
        try:
            _, _, meta = read_shard_schema(path)
        except (ValueError, OSError):
            continue  # not ours to judge
        source_dir = meta.get("source_dir")
        if meta.get("source") != "rsu-sf" or not isinstance(source_dir, str):
            continue
        resolved = Path(source_dir).resolve()
        if resolved != root and root not in resolved.parents:
            continue  # converted from another tree (or another --dataset root): keep
        if not resolved.is_dir():
            why = f"its source {source_dir} is gone"
        else:
            why = f"its source {source_dir} is not converted with these options ({why_not.get(str(resolved), 'not selected')})"
        path.unlink()
        removed.append((str(path), why))
    return removed


def convert(src: str | Path, dst: str | Path, *, dataset: str | None = None, camera: str = "prefer",
            alpha: float = DEFAULT_ALPHA, progress: bool = True, rehash: bool = False, chunk: int | None = None,
            on_chunk: OnChunk | None = None) -> ConvertReport:
    """Convert every client/split found under ``src``; write ``<dst>/convert_report.json``.

    Options and paths are checked first (:class:`ConvertOptionError`, nothing written);
    ``rehash`` digests every source even where size and mtime match; ``chunk`` is the files per
    chunk (default :data:`CHUNK`); ``on_chunk(source, index, record)`` runs after each chunk is staged.
    """
    options = check_options(alpha, camera, dataset)
    chunk = CHUNK if chunk is None else chunk
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ConvertOptionError("chunk", f"{chunk!r}: must be an integer >= 1")
    src, dst = check_paths(src, dst)
    layout = discover(src, dataset=dataset, camera=camera)
    dst.mkdir(parents=True, exist_ok=True)
    report = ConvertReport(str(src), str(dst), skipped=list(layout.skipped), options=options.to_json())
    with _locked(dst):
        for source in layout.sources:
            report.splits.append(convert_split(source, dst, options, progress, rehash=rehash, chunk=chunk,
                                               on_chunk=on_chunk))
        report.removed = _remove_stale(src, dst, layout, report)
        if progress:
            for path, why in report.removed:
                print(f"removed {path}: {why}", file=sys.stderr)
        staging = dst / STAGING
        if staging.exists() and not any(staging.rglob("*.json")):
            shutil.rmtree(staging, ignore_errors=True)
        _write_json(dst / REPORT_NAME, report.to_json())
    return report


def format_report(report: ConvertReport, max_per_reason: int = 50) -> str:
    """A readable summary: one line per split, what was redone and why, then the skipped files by reason."""
    lines = [f"{'client':24s} {'split':6s} {'pairs':>7s} {'skipped':>8s}  status"]
    for r in report.splits:
        lines.append(f"{r.client_id:24s} {r.split:6s} {r.pairs:7d} {len(r.skipped):8d}  {r.status}")
    skipped = report.all_skipped()
    lines.append(f"{sum(r.pairs for r in report.splits)} pairs converted, {len(skipped)} entries skipped")
    lines.extend(report.actions())
    by_reason: dict[str, list[str]] = {}
    for path, why in skipped:
        by_reason.setdefault(why, []).append(path)
    for why, paths in by_reason.items():
        lines.append(f"skipped ({len(paths)}): {why}")
        lines.extend(f"  {p}" for p in paths[:max_per_reason])
        if len(paths) > max_per_reason:
            lines.append(f"  ... {len(paths) - max_per_reason} more, see {Path(report.dst) / REPORT_NAME}")
    return "\n".join(lines)
