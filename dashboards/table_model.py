"""A paper-style table as a value (multi-level column header, labelled rows, mean ± std cells)
and its Markdown and HTML renderings."""
from __future__ import annotations

import html
import math
from dataclasses import dataclass, field
from itertools import groupby

import numpy as np


@dataclass(frozen=True)
class Cell:
    """One table entry: the values of the runs it summarises (one per seed), already scaled."""

    values: tuple[float, ...]
    note: str = ""  # footnote mark, e.g. "†"
    digits: int = 2

    @property
    def mean(self) -> float:
        return float(np.mean(self.values))

    @property
    def std(self) -> float:
        """Sample standard deviation over seeds (0 for one seed)."""
        return float(np.std(self.values, ddof=1)) if len(self.values) > 1 else 0.0

    def text(self) -> str:
        if not self.values or any(math.isnan(v) for v in self.values):
            return "-"
        s = f"{self.mean:.{self.digits}f}"
        if len(self.values) > 1:
            s += f" ± {self.std:.{self.digits}f}"
        return s + self.note


@dataclass
class Table:
    key: str  # file-name friendly id, e.g. "generalization"
    title: str
    caption: str
    columns: list[tuple[str, ...]]  # one header path per data column, e.g. ("On Seen Clients", "Full", "epe3d (cm) ↓")
    rows: list[tuple[str, list[Cell | None]]] = field(default_factory=list)
    row_header: str = "Method"
    notes: list[str] = field(default_factory=list)
    bold_min: list[int] = field(default_factory=list)  # columns whose lowest mean is highlighted
    bold_skip: set[str] = field(default_factory=set)  # rows never highlighted (the paper skips Central Learning)

    def cell(self, row_label: str, column: tuple[str, ...]) -> Cell | None:
        j = self.columns.index(column)
        return next(cells[j] for label, cells in self.rows if label == row_label)

    def labels(self) -> list[str]:
        return [label for label, _ in self.rows]

    def _best(self) -> dict[int, float]:
        best = {}
        for j in self.bold_min:
            means = [cells[j].mean for label, cells in self.rows
                     if label not in self.bold_skip and cells[j] is not None and cells[j].values]
            if means:
                best[j] = min(means)
        return best


def _texts(t: Table) -> list[tuple[str, list[str]]]:
    best = t._best()
    out = []
    for label, cells in t.rows:
        texts = []
        for j, c in enumerate(cells):
            s = "-" if c is None else c.text()
            if c is not None and j in best and label not in t.bold_skip and c.values and math.isclose(c.mean, best[j]):
                s = f"**{s}**"
            texts.append(s)
        out.append((label, texts))
    return out


def to_markdown(t: Table) -> str:
    header = [t.row_header, *(" / ".join(p for p in col if p) for col in t.columns)]
    lines = [f"**{t.title}.** {t.caption}", "", "| " + " | ".join(header) + " |",
             "|" + "---|" + "---:|" * len(t.columns)]
    for label, texts in _texts(t):
        lines.append("| " + " | ".join([label, *texts]) + " |")
    lines += [""] + [f"{n}" for n in t.notes]
    return "\n".join(lines).rstrip() + "\n"


def to_html(t: Table) -> str:
    depth = max(len(c) for c in t.columns) if t.columns else 1
    cols = [tuple(c) + ("",) * (depth - len(c)) for c in t.columns]
    head = []
    for level in range(depth):
        cells = [f'<th rowspan="{depth}">{html.escape(t.row_header)}</th>'] if level == 0 else []
        for _, group in groupby(enumerate(cols), key=lambda ic: ic[1][: level + 1]):
            group = list(group)
            text = group[0][1][level]
            cells.append(f'<th colspan="{len(group)}">{html.escape(text)}</th>')
        head.append("<tr>" + "".join(cells) + "</tr>")
    body = []
    for label, texts in _texts(t):
        tds = "".join(f"<td>{'<b>' + html.escape(s[2:-2]) + '</b>' if s.startswith('**') else html.escape(s)}</td>" for s in texts)
        body.append(f"<tr><th class='row'>{html.escape(label)}</th>{tds}</tr>")
    notes = "".join(f"<p class='note'>{html.escape(n)}</p>" for n in t.notes)
    return (f"<figure class='table' id='{html.escape(t.key)}'><figcaption><b>{html.escape(t.title)}.</b> "
            f"{html.escape(t.caption)}</figcaption><table><thead>{''.join(head)}</thead><tbody>{''.join(body)}</tbody>"
            f"</table>{notes}</figure>")
