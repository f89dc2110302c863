"""Failure causes travel as a type (fedrsu.fl.wire.FailureCause), set where a failure happens: no module
builds a failure outside the executors and the round protocols, and none reads a cause back from text."""
from __future__ import annotations

import ast
from pathlib import Path

from fedrsu.common import tracking_schema as S
from fedrsu.fl.wire import ClientFailure, FailureCause

ROOT = Path(__file__).resolve().parents[1]
# where a ClientFailure is made: the executors (what ran on a client and how it failed), a round protocol
# (an upload it refuses) and the wire type itself (ClientFailure.missing: nothing came back)
BUILDERS = {"fedrsu/fl/wire.py", "fedrsu/fl/execution.py", "actors/ray_executor.py", "fedrsu/fl/privacy/server.py"}


def modules():
    for top in ("fedrsu", "actors", "dashboards"):
        for path in sorted((ROOT / top).rglob("*.py")):
            yield str(path.relative_to(ROOT)), ast.parse(path.read_text())


def _name(node: ast.AST) -> str:
    return node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else ""


ERRORS = {"exc", "err", "error", "cause", "e"}


def _reads_text(node: ast.AST) -> bool:
    """``x.reason`` (a failure's words) or ``str(exc)`` (an exception's)."""
    return (isinstance(node, ast.Attribute) and node.attr == "reason") or (
        isinstance(node, ast.Call) and _name(node.func) == "str" and len(node.args) == 1
        and _name(node.args[0]) in ERRORS)


def test_failures_are_built_only_by_the_executors_and_the_round_protocols():
    built = sorted({path for path, tree in modules() for node in ast.walk(tree)
                    if isinstance(node, ast.Call) and _name(node.func) == "ClientFailure"})
    assert set(built) <= BUILDERS, set(built) - BUILDERS
    assert "actors/ray_executor.py" in built  # the check sees the calls it is about


def test_no_module_reads_a_cause_back_from_a_reason_or_an_error_message():
    found = []
    for path, tree in modules():
        for node in ast.walk(tree):
            # x.reason.startswith(...), str(exc).startswith(...), "late" in x.reason, "creation task" in str(exc)
            if isinstance(node, ast.Call) and _name(node.func) in ("startswith", "endswith") \
                    and isinstance(node.func, ast.Attribute) and _reads_text(node.func.value):
                found.append(f"{path}:{node.lineno}")
            if isinstance(node, ast.Compare) and any(isinstance(op, (ast.In, ast.NotIn)) for op in node.ops) \
                    and any(_reads_text(c) for c in node.comparators):
                found.append(f"{path}:{node.lineno}")
    assert not found, found


def test_the_causes_are_the_dropped_tables_column_and_only_errors_are_deterministic():
    assert {c.value for c in FailureCause} == {S.CAUSE_ERROR, S.CAUSE_FAULT, S.CAUSE_LATE}
    assert [ClientFailure("c", "why", c).deterministic for c in FailureCause] == [True, False, False]
    assert ClientFailure("c", "why").cause is FailureCause.ERROR
