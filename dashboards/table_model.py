"""A paper-style table as a value (multi-level column header, labelled rows, mean ± std cells)
and its Markdown and HTML renderings.

Bold marks the best mean of a column (lowest in ``bold_min``, highest in ``bold_max``) among the rows not in
``bold_skip``, and only where it beats the ``reference`` row (the zero-flow answer): a method no better than
predicting no motion is never "best". A table in which no method beats the reference in some columns says so in
one line above it (:meth:`Table.warning`). Row labels may carry links (``links``: the runs behind the row)."""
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
    bold_max: list[int] = field(default_factory=list)  # columns whose highest mean is highlighted
    bold_skip: set[str] = field(default_factory=set)  # rows never highlighted (the paper skips Central Learning)
    reference: str | None = None  # the label of the reference row (zero flow) a highlighted cell must beat
    row_runs: dict[str, list[str]] = field(default_factory=dict)  # row label -> the run ids it summarises
    links: dict[str, list[tuple[str, str]]] = field(default_factory=dict)  # row label -> [(text, url)] after it

    def cell(self, row_label: str, column: tuple[str, ...]) -> Cell | None:
        j = self.columns.index(column)
        return next(cells[j] for label, cells in self.rows if label == row_label)

    def labels(self) -> list[str]:
        return [label for label, _ in self.rows]

    def _means(self, j: int, skip: set[str]) -> list[float]:
        return [cells[j].mean for label, cells in self.rows
                if label not in skip and label != self.reference and cells[j] is not None and cells[j].values]

    def _reference_mean(self, j: int) -> float | None:
        if self.reference is None:
            return None
        cells = next((c for label, c in self.rows if label == self.reference), None)
        return cells[j].mean if cells is not None and cells[j] is not None and cells[j].values else None

    def _beats(self, j: int, value: float) -> bool:
        """Whether ``value`` in column ``j`` is strictly better than the reference row's (True without one)."""
        ref = self._reference_mean(j)
        if ref is None:
            return True
        return value > ref if j in self.bold_max else value < ref

    def _best(self) -> dict[int, float]:
        best = {}
        for j in (*self.bold_min, *self.bold_max):
            means = self._means(j, self.bold_skip)
            if means:
                value = max(means) if j in self.bold_max else min(means)
                if self._beats(j, value) and not math.isnan(value):
                    best[j] = value
        return best

    def losing_columns(self) -> list[int]:
        """The ranked columns with a reference value in which no row (Central Learning included) beats it."""
        out = []
        for j in (*self.bold_min, *self.bold_max):
            means = self._means(j, set())
            if self._reference_mean(j) is not None and means and not any(self._beats(j, m) for m in means):
                out.append(j)
        return sorted(out)

    def warning(self) -> str | None:
        """"Every method is worse than predicting zero flow on ..." when some ranked columns have no method
        beating the reference row; None otherwise."""
        losing = self.losing_columns()
        if not losing:
            return None
        ranked = {*self.bold_min, *self.bold_max}
        if set(losing) == {j for j in ranked if self._reference_mean(j) is not None}:
            where = "every column of this table"
        else:
            groups: dict[str, list[str]] = {}
            for j in losing:
                *head, last = self.columns[j]
                groups.setdefault(" / ".join(h for h in head if h), []).append(last.split(" (")[0])
            where = "; ".join(f"{h}: {', '.join(ms)}" if h else ", ".join(ms) for h, ms in groups.items())
        return f"Every method is worse than predicting zero flow on {where} (row '{self.reference}')."


def _texts(t: Table) -> list[tuple[str, list[str]]]:
    best = t._best()
    out = []
    for label, cells in t.rows:
        texts = []
        for j, c in enumerate(cells):
            s = "-" if c is None else c.text()
            if (c is not None and j in best and label not in t.bold_skip and label != t.reference and c.values
                    and math.isclose(c.mean, best[j])):
                s = f"**{s}**"
            texts.append(s)
        out.append((label, texts))
    return out


def to_markdown(t: Table) -> str:
    header = [t.row_header, *(" / ".join(p for p in col if p) for col in t.columns)]
    warning = t.warning()
    lines = [f"**{t.title}.** {t.caption}", "", *([f"**{warning}**", ""] if warning else []),
             "| " + " | ".join(header) + " |", "|" + "---|" + "---:|" * len(t.columns)]
    for label, texts in _texts(t):
        links = " ".join(f"[{text}]({url})" for text, url in t.links.get(label, []))
        lines.append("| " + " | ".join([f"{label} {links}" if links else label, *texts]) + " |")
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
        links = "".join(f" <a class='run' href='{html.escape(url)}'>{html.escape(text)}</a>" for text, url in t.links.get(label, []))
        body.append(f"<tr><th class='row'>{html.escape(label)}{links}</th>{tds}</tr>")
    notes = "".join(f"<p class='note'>{html.escape(n)}</p>" for n in t.notes)
    warning = t.warning()
    above = f"<p class='warning'>{html.escape(warning)}</p>" if warning else ""
    return (f"<figure class='table' id='{html.escape(t.key)}'><figcaption><b>{html.escape(t.title)}.</b> "
            f"{html.escape(t.caption)}</figcaption>{above}<table><thead>{''.join(head)}</thead><tbody>{''.join(body)}</tbody>"
            f"</table>{notes}</figure>")
