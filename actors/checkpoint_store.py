"""Round checkpoints on disk: the directory a Tune trial reports with ``tune.Checkpoint``.

``state.pkl`` holds :meth:`fedrsu.fl.experiment.Experiment.checkpoint` (global weights, server
optimizer and hook state, every client's personal state, RNG states, metric history, config);
``meta.json`` holds what the trial needs before it restores (next round, its MLflow run id).
The state is a pickle: load only checkpoints from your own Tune storage, as Tune itself does.
"""
from __future__ import annotations

import json
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fedrsu.fl.experiment import CheckpointError

STATE_FILE = "state.pkl"
META_FILE = "meta.json"


@dataclass
class StoredCheckpoint:
    state: dict[str, Any]
    meta: dict[str, Any]


def save_checkpoint(directory: str | Path, state: dict[str, Any], meta: dict[str, Any]) -> Path:
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    with open(d / STATE_FILE, "wb") as fh:
        pickle.dump(state, fh, protocol=pickle.HIGHEST_PROTOCOL)
    (d / META_FILE).write_text(json.dumps({**meta, "round": state["round"]}, indent=1, sort_keys=True))
    return d


def load_checkpoint(directory: str | Path) -> StoredCheckpoint:
    d = Path(directory)
    for name in (STATE_FILE, META_FILE):
        if not (d / name).is_file():
            raise CheckpointError(f"{d / name}: missing; not a fedrsu round checkpoint")
    try:
        meta = json.loads((d / META_FILE).read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{d / META_FILE}: invalid JSON: {exc}") from exc
    try:
        with open(d / STATE_FILE, "rb") as fh:
            state = pickle.load(fh)
    except (pickle.UnpicklingError, EOFError) as exc:
        raise CheckpointError(f"{d / STATE_FILE}: unreadable checkpoint: {exc}") from exc
    if not isinstance(state, dict) or state.get("round") != meta.get("round"):
        raise CheckpointError(f"{d}: {STATE_FILE} and {META_FILE} disagree on the round")
    return StoredCheckpoint(state, meta)
