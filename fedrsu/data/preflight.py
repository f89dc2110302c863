"""Pre-flight: does every client a run needs have its data, before any actor starts?

A client actor opens its shards where it runs (:mod:`fedrsu.data.training.sources`); a missing
or broken shard only surfaces when the actors start, after Ray, the placement groups and an
MLflow run exist, and Tune then retries a trial that cannot succeed. This module checks the
same files up front, from the driver, and names every client that would fail together with
the fixes: convert the release (``python -m fedrsu.data convert --src ROOT --dst DIR``), drop the clients
(``--set data.clients=[...]`` / ``--set data.unseen_clients=[...]``), or run on synthetic data
(``--set data.source=synthetic``).

Pure: no Ray, no MLflow, and no FL plan. The caller says which clients a run reads and which
of them must train (``fedrsu.fl.plan.plan_clients`` knows; see :func:`needs_from_specs`). Every
shard's footer is read (schema, metadata, row counts), then its values are read and validated as a
client would (:func:`fedrsu.data.shards.check_shard_values`: nulls, NaN/inf, coordinates beyond
``MAX_ABS_COORD_M``, checksums, unique pair ids) within :data:`VALUE_BUDGET_BYTES` of decoded
data: all of a small trial's shards, else a sample of each shard's row groups seeded by the data
seed and the shard's client and split (the same groups on every run). Synthetic data is generated
where the client runs and needs no check.
"""
from __future__ import annotations

import random
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import pyarrow as pa
import pyarrow.parquet as pq

from fedrsu.config import DataConfig
from fedrsu.common.configtools import ConfigError
from fedrsu.data.shards import COLUMNS, ShardError, check_shard_values, read_shard_schema, shard_path
from fedrsu.data.training.sources import EVAL_SPLITS

__all__ = ["ClientNeed", "DataProblem", "DataPreflightError", "check_client_data", "needs_from_specs",
           "preflight_message", "require_client_data"]

REQUIRED_COLUMNS = ("pair_id",) + tuple(c.name for c in COLUMNS if c.required)
VALUE_BUDGET_BYTES = 256 << 20  # decoded shard bytes whose values the pre-flight reads (about a second or two)


@dataclass(frozen=True)
class ClientNeed:
    """One client whose shards a run reads: its training split if ``train``, its evaluation split
    (test or val) if ``evaluate``."""

    client_id: str
    train: bool
    evaluate: bool


@dataclass(frozen=True)
class DataProblem:
    client_id: str  # "" for a problem of the whole shard directory
    path: str
    reason: str
    missing: bool = True  # the file (or directory) is absent, as opposed to present but unusable

    def line(self) -> str:
        who = f"client '{self.client_id}'" if self.client_id else "data.shard_dir"
        return f"{who}: {self.reason} ({self.path})"


class DataPreflightError(ConfigError):
    """Some client a run needs has no usable data; ``problems`` lists each one."""

    def __init__(self, key: str, message: str, problems: Sequence[DataProblem]):
        self.problems = list(problems)
        super().__init__(key, message)


def needs_from_specs(specs: Iterable) -> list[ClientNeed]:
    """The shards that a plan's client specs read (duck-typed ``fedrsu.fl.plan.ClientSpec``: a client
    that pools several sources trains on each of them; ``eval_source`` is read for its test split)."""
    train: dict[str, bool] = {}
    evaluate: dict[str, bool] = {}
    for spec in specs:
        for src in spec.train_sources:
            train[src] = True
            evaluate.setdefault(src, False)
        if spec.eval_source:
            evaluate[spec.eval_source] = True
            train.setdefault(spec.eval_source, False)
    return [ClientNeed(c, train[c], evaluate[c]) for c in train]


def _check_file(client: str, path: Path, split: str, need_rows: bool) -> DataProblem | None:
    try:
        holds, holds_split, _ = read_shard_schema(path)
        f = pq.ParquetFile(path)
        names = set(f.schema_arrow.names)
        rows = f.metadata.num_rows
    except ShardError as exc:
        return DataProblem(client, str(path), f"{split} shard unreadable: {str(exc).split(': ', 1)[-1]}", missing=False)
    except (pa.ArrowException, OSError) as exc:
        return DataProblem(client, str(path), f"{split} shard unreadable: {exc}", missing=False)
    lacking = [c for c in REQUIRED_COLUMNS if c not in names]
    if lacking:
        return DataProblem(client, str(path), f"{split} shard lacks the column(s) {lacking} of the shard schema",
                           missing=False)
    if holds and holds != client:
        return DataProblem(client, str(path), f"{split} shard holds client '{holds}', not '{client}'", missing=False)
    if need_rows and rows == 0:
        return DataProblem(client, str(path), f"{split} shard has 0 pairs, so the client cannot train "
                                              "(re-convert it, or move it to data.unseen_clients)", missing=False)
    return None


def _value_plan(files: Sequence[tuple[str, Path, str]], budget: int, seed: int) -> dict[Path, list[int] | None]:
    """The row groups whose values to read per shard: all (None) when every shard fits ``budget``
    together, else a seeded sample of each shard's groups worth its share of the budget (its size
    over the total; at least one group)."""
    sizes = {}
    for _, path, _ in files:
        with pq.ParquetFile(path) as f:
            sizes[path] = [f.metadata.row_group(g).total_byte_size for g in range(f.num_row_groups)]
    total = sum(sum(s) for s in sizes.values())
    if total <= budget:
        return {path: None for path in sizes}
    plan: dict[Path, list[int] | None] = {}
    for client, path, split in files:
        order = list(range(len(sizes[path])))
        random.Random(f"{seed}:{client}/{split}").shuffle(order)
        share, used, chosen = budget * sum(sizes[path]) / total, 0, []
        for g in order:
            if chosen and used + sizes[path][g] > share:
                break
            chosen.append(g)
            used += sizes[path][g]
        plan[path] = chosen
    return plan


def _check_values(cfg: DataConfig, files: Sequence[tuple[str, Path, str]], budget: int) -> list[DataProblem]:
    problems = []
    plan = _value_plan(files, budget, cfg.seed)
    for client, path, split in files:
        try:
            check_shard_values(path, plan[path])
        except ShardError as exc:
            where = "".join([f" row {exc.row}" if exc.row is not None else "",
                             f" column '{exc.column}'" if exc.column else ""])
            problems.append(DataProblem(client, str(path), f"{split} shard{where}: {exc.detail}", missing=False))
    return problems


def check_client_data(cfg: DataConfig, needs: Iterable[ClientNeed],
                      value_budget: int = VALUE_BUDGET_BYTES) -> list[DataProblem]:
    """Every problem that would stop a client actor from loading its data (empty: all fine); the
    values of up to ``value_budget`` decoded bytes of the shards are read and checked too."""
    if cfg.source != "shards":
        return []
    if not cfg.shard_dir:
        return [DataProblem("", "data.shard_dir", "not set (required when data.source is 'shards')")]
    root = Path(cfg.shard_dir).expanduser().resolve()
    if not root.is_dir():
        what = "is not a directory" if root.exists() else "does not exist"
        return [DataProblem("", str(root), f"shard directory {what}")]
    problems: list[DataProblem] = []
    readable: list[tuple[str, Path, str]] = []  # (client, shard, split) whose footer passed: their values next
    for need in needs:
        if need.train:
            path = shard_path(root, need.client_id, "train")
            if not path.exists():
                problems.append(DataProblem(need.client_id, str(path), "training shard not found"))
            elif (p := _check_file(need.client_id, path, "train", need_rows=True)) is not None:
                problems.append(p)
            else:
                readable.append((need.client_id, path, "train"))
        if need.evaluate:
            paths = {s: shard_path(root, need.client_id, s) for s in EVAL_SPLITS}
            found = next(((s, p) for s, p in paths.items() if p.exists()), None)
            if found is None:
                if not need.train:  # an evaluation-only client without an evaluation split has nothing to do
                    problems.append(DataProblem(need.client_id, " or ".join(str(p) for p in paths.values()),
                                                "evaluation shard (test or val) not found"))
            elif (p := _check_file(need.client_id, found[1], found[0], need_rows=False)) is not None:
                problems.append(p)
            else:
                readable.append((need.client_id, found[1], found[0]))
    return problems + _check_values(cfg, readable, value_budget)


def preflight_message(cfg: DataConfig, problems: Sequence[DataProblem], what: str = "the run") -> str:
    """The problems, one per line, then the fixes (naming the clients that would remain)."""
    lines = [f"{what} cannot load the data of every client it needs (data.source=shards, "
             f"data.shard_dir={cfg.shard_dir}):"]
    lines += [f"  {p.line()}" for p in problems]
    bad = {p.client_id for p in problems if p.client_id}
    fixes = ["convert the release into the shard directory: python -m fedrsu.data convert --src RSU_SF_ROOT "
             f"--dst {cfg.shard_dir}"]
    if bad:
        keep = [c for c in cfg.clients if c not in bad]
        keep_unseen = [c for c in cfg.unseen_clients if c not in bad]
        if keep and any(c in bad for c in cfg.clients):
            fixes.append(f"or drop them: --set 'data.clients=[{', '.join(keep)}]'")
        if any(c in bad for c in cfg.unseen_clients):
            fixes.append(f"{'and' if len(fixes) > 1 else 'or drop them:'} --set 'data.unseen_clients=[{', '.join(keep_unseen)}]'")
    fixes.append("or run on synthetic data: --set data.source=synthetic")
    return "\n".join(lines + ["fix: " + fixes[0], *(f"     {f}" for f in fixes[1:])])


def require_client_data(cfg: DataConfig, needs: Iterable[ClientNeed], what: str = "the run") -> None:
    """Raise :class:`DataPreflightError` (a :class:`ConfigError`, so never retried) naming every
    client whose data is missing or unusable, with the fixes."""
    problems = check_client_data(cfg, needs)
    if problems:
        key = "data.shard_dir" if all(not p.client_id for p in problems) else "data.clients"
        raise DataPreflightError(key, preflight_message(cfg, problems, what), problems)
