"""The dashboards read MLflow without the Ray layer: every dashboards module imports with ``ray``
and ``actors`` blocked, and the tracking schema is pure (standard library only)."""
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=300,
                         cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


BLOCK = """
import importlib, pkgutil, sys

class Block:
    def __init__(self, blocked):
        self.blocked = blocked

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in self.blocked:
            raise ImportError(f"{name} is blocked in this test")
        return None
"""


def test_every_dashboards_module_imports_without_ray_or_actors():
    out = _run(BLOCK + """
sys.meta_path.insert(0, Block({"ray", "actors"}))
import dashboards
names = sorted(m.name for m in pkgutil.walk_packages(dashboards.__path__, "dashboards."))
assert {"dashboards.report", "dashboards.figures", "dashboards.flow_figure", "dashboards.store"} <= set(names), names
for name in names:
    importlib.import_module(name)
assert not any(m.split(".")[0] in ("ray", "actors") for m in sys.modules)
print("imported", len(names))
""")
    assert out.startswith("imported")


def test_tracking_schema_imports_only_the_standard_library():
    out = _run(BLOCK + """
before = set(sys.modules)
sys.meta_path.insert(0, Block({"ray", "mlflow", "torch", "numpy", "open3d", "actors", "dashboards"}))
import fedrsu.common.tracking_schema as S
new = {m.split(".")[0] for m in set(sys.modules) - before}
assert new <= {"fedrsu"} | set(sys.stdlib_module_names), new
print(S.client_metric("dair_v2x/yizhuang02", "epe3d"))
""")
    assert out.split() == ["client/dair_v2x/yizhuang02/epe3d"]
