"""docs/ALGORITHMS.md's algorithm table is the registry's (``python -m fedrsu.fl.algorithms --markdown``)."""
from pathlib import Path

import pytest

from fedrsu.fl.algorithms import algorithm_entry, algorithm_names
from fedrsu.fl.algorithms.__main__ import doc_table, main, markdown_table, with_table

DOC = Path(__file__).resolve().parents[1] / "docs" / "ALGORITHMS.md"
REGENERATE = "python -m fedrsu.fl.algorithms --markdown --write docs/ALGORITHMS.md"


def test_doc_table_is_generated_from_the_registry():
    documented = doc_table(DOC.read_text())
    assert documented == markdown_table(), (
        f"docs/ALGORITHMS.md's algorithm table differs from the registry; regenerate it with `{REGENERATE}`")


def test_every_algorithm_has_a_display_name_and_a_distinct_order():
    entries = [algorithm_entry(n) for n in algorithm_names()]
    assert all(e.display and e.summary for e in entries)
    assert len({e.order for e in entries}) == len(entries)
    ordered = algorithm_names(ordered=True)
    assert ordered[:3] == ["central", "local", "fedavg"] and sorted(ordered) == algorithm_names()
    assert algorithm_entry("fedprox_ft").display == "FedProx+FT"


def test_markdown_option_prints_and_writes_the_table(tmp_path, capsys):
    main(["--markdown"])
    assert capsys.readouterr().out == markdown_table()
    doc = tmp_path / "doc.md"
    doc.write_text(with_table(DOC.read_text(), "| stale |\n"))
    assert doc_table(doc.read_text()) == "| stale |\n"
    main(["--markdown", "--write", str(doc)])
    assert doc.read_text() == with_table(DOC.read_text(), markdown_table())
    with pytest.raises(ValueError, match="markers"):
        doc_table("no table here")
