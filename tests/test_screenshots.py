"""``python -m dashboards.screenshots`` (docs/screenshots/): bad input is one error line and exit 2; the report's
first table is cut out with the report's own style."""
from __future__ import annotations

from dashboards.screenshots import first_table_page, main


def test_no_store_is_one_error_line_and_exit_2(tmp_path, capsys):
    assert main(["--project-dir", str(tmp_path), "--out", str(tmp_path / "shots")]) == 2
    err = capsys.readouterr().err
    assert err == (f"error: no MLflow store {tmp_path / 'mlflow.db'}, --project-dir {tmp_path} "
                   "(give the sweep's project directory, or --run-smoke)\n")
    assert not (tmp_path / "shots").exists()


def test_the_first_table_page_has_the_reports_style_and_first_table_only():
    from dashboards.page import Section, html_page
    from dashboards.table_model import Cell, Table

    tables = [Table(k, k.title(), "c", [("epe3d (cm) ↓",)], rows=[("m", [Cell((1.0,))])]) for k in ("first", "second")]
    page = first_table_page(html_page("r", [], [Section("s", "s", [], tables)]))
    assert "<style>" in page and "id='first'" in page and "id='second'" not in page and page.count("<table>") == 1
