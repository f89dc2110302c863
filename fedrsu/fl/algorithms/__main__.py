"""``python -m fedrsu.fl.algorithms``: list registered algorithms and their hyperparameters.

``--markdown`` prints the algorithm table of docs/ALGORITHMS.md (the lines between its
``algorithms-table`` markers), generated from the registry in the paper's table order;
``--markdown --write docs/ALGORITHMS.md`` puts it between the markers of that file.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from fedrsu.fl.algorithm import AlgorithmEntry
from fedrsu.fl.algorithms import algorithm_entry, algorithm_names

TABLE_START = "<!-- algorithms-table:start (generated: python -m fedrsu.fl.algorithms --markdown) -->"
TABLE_END = "<!-- algorithms-table:end -->"
KIND_LABELS = {"baseline": "baseline", "gfl": "gFL", "pfl": "pFL"}
HEADER = ("name", "display", "kind", "paper", "what differs from FedAvg", "defaults")


def _value(v: Any) -> str:
    return f"{v:g}" if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)


def table_row(entry: AlgorithmEntry) -> str:
    defaults = ", ".join(f"{h.name} {_value(h.default)}" + (f" in {h.range}" if h.range else "") for h in entry.hparams)
    cells = (f"`{entry.name}`", entry.display, KIND_LABELS.get(entry.kind, entry.kind), entry.paper, entry.summary, defaults)
    return _row(c.replace("|", "\\|") for c in cells)  # an escaped pipe stays inside its cell, code spans too


def _row(cells) -> str:
    return "|" + "|".join(f" {c} " if c else " " for c in cells) + "|"


def markdown_table() -> str:
    """The table, one row per algorithm in the paper's order (``AlgorithmEntry.order``)."""
    lines = [_row(HEADER), _row(["---"] * len(HEADER))]
    lines += [table_row(algorithm_entry(name)) for name in algorithm_names(ordered=True)]
    return "\n".join(lines) + "\n"


def doc_table(text: str) -> str:
    """The table between the markers of a document's text (ValueError without both markers)."""
    start, end = text.find(TABLE_START), text.find(TABLE_END)
    if start < 0 or end < start:
        raise ValueError(f"no '{TABLE_START}' ... '{TABLE_END}' markers")
    return text[start + len(TABLE_START):end].lstrip("\n")


def with_table(text: str, table: str) -> str:
    """``text`` with the table between its markers replaced by ``table``."""
    doc_table(text)  # both markers present, in order
    start, end = text.index(TABLE_START) + len(TABLE_START), text.index(TABLE_END)
    return text[:start] + "\n" + table + text[end:]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m fedrsu.fl.algorithms", description=__doc__.splitlines()[0])
    p.add_argument("--markdown", action="store_true", help="print the docs/ALGORITHMS.md table instead")
    p.add_argument("--write", metavar="FILE", help="with --markdown: replace the table between FILE's markers")
    args = p.parse_args([] if argv is None else argv)
    if args.write and not args.markdown:
        p.error("--write needs --markdown")
    if args.markdown:
        if args.write:
            path = Path(args.write)
            path.write_text(with_table(path.read_text(), markdown_table()))
            print(f"wrote the algorithm table into {path}")
        else:
            print(markdown_table(), end="")
        return
    for name in algorithm_names():
        entry = algorithm_entry(name)
        print(f"{name:<14} [{entry.kind}] {entry.display}: {entry.paper}")
        for h in entry.hparams:
            print(f"    {h.name} = {h.default!r}: {h.doc}")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
