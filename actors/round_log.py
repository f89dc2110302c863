"""Per-round participation log: who was sampled, who arrived, who was dropped and why, bytes per client.

The server actor logs one line per round and hands the full record to the trial, which
stores it next to the round's metrics (MLflow artifact ``rounds/round_NNNN.json``).
"""
from __future__ import annotations

import dataclasses
from typing import Any

from fedrsu.fl.round import RoundRecord


def record_dict(record: RoundRecord, restored: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """A JSON-ready dict of one round (with who was ``asked`` to train and who of them ``failed``);
    ``restored``: clients restored from the last checkpoint after it."""
    return {**dataclasses.asdict(record), "asked": record.asked, "failed": record.failed, "restored": list(restored)}


def summary_line(record: RoundRecord) -> str:
    dropped = "; ".join(f"{c} ({why})" for c, why in record.dropped.items()) or "none"
    return (f"round {record.round}: sampled {len(record.sampled)}, arrived {len(record.arrived)} "
            f"[{', '.join(record.arrived)}], dropped {len(record.dropped)}: {dropped}; "
            f"{record.bytes_down} B down, {record.bytes_up} B up, {record.duration_s:.2f} s")
