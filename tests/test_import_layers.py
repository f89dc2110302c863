"""The floors of the core (docs/ARCHITECTURE.md, "The folder map") hold, and breaking one is caught.

The contracts live in pyproject.toml (``[tool.importlinter]``) and are checked by
import-linter on the static import graph (lazy imports inside functions count too). A
second check imports the lower floors with open3d, OpenCV and pyarrow made unimportable.
"""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")


def lint(project: Path) -> subprocess.CompletedProcess:
    # PYTHONPATH first: grimp then analyses the copy in ``project``, not the editable install
    env = {"PYTHONPATH": str(project), "PATH": "/usr/bin:/bin", "HOME": str(project)}
    return subprocess.run([str(LINT), "--no-cache", str(project / "pyproject.toml")], cwd=project,
                          capture_output=True, text=True, timeout=300, env=env)


def copy_project(dst: Path) -> Path:
    for name in ("fedrsu", "actors", "dashboards"):
        shutil.copytree(ROOT / name, dst / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", dst / "pyproject.toml")
    return dst


def test_the_layer_contracts_hold():
    out = lint(ROOT)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert re.search(r"Contracts: \d+ kept, 0 broken", out.stdout), out.stdout[-2000:]


def contract_name(contract_id: str) -> str:
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    return next(c["name"] for c in contracts if c["id"] == contract_id)


WRONG_IMPORTS = [
    ("fedrsu/config/schema.py", "import fedrsu.fl.experiment", "floors"),  # a lower floor imports a higher one
    ("fedrsu/fl/round.py", "import fedrsu.data.training.sources", "floors"),  # the FL engine knows no data
    ("fedrsu/fl/local.py", "import fedrsu.sceneflow.ops", "floors"),  # ... and no scene flow
    ("fedrsu/sceneflow/losses.py", "from fedrsu.fl.algorithm import Algorithm", "floors"),  # scene flow knows no FL
    ("fedrsu/common/params.py", "import fedrsu.catalog", "floors"),  # the foundations import nothing of fedrsu
    ("fedrsu/fl/algorithm.py", "import fedrsu.fl.round", "fl-engine"),
    ("fedrsu/fl/participation.py", "import cv2", "fl-knows-no-sensors"),
    ("fedrsu/fl/experiment.py", "from fedrsu.fl.client import FLClient", "server-knows-no-client"),
    ("fedrsu/data/sim/lidar.py", "import fedrsu.data.rsusf.layout", "sim-vs-release"),
    ("fedrsu/data/shards.py", "import fedrsu.data.training.batching", "data-by-job"),
    ("fedrsu/data/pairs.py", "import fedrsu.data.sim.world", "shared-data-formats"),
    ("fedrsu/fl/round.py", "import ray", "core-knows-no-ray"),
    ("dashboards/tables.py", "import actors.tracking", "dashboards-read-mlflow-only"),
]


def test_every_contract_has_a_wrong_import_that_breaks_it():
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    assert {c["id"] for c in contracts} == {case[2] for case in WRONG_IMPORTS}


def test_the_folders_are_the_floors_and_say_so():
    """``ls fedrsu`` shows the floors (at most 15 entries), and every package says its job in its docstring."""
    entries = [p for p in (ROOT / "fedrsu").iterdir() if p.name != "__pycache__"]
    assert len(entries) <= 15, sorted(p.name for p in entries)
    floors = {layer for c in tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
              if c["id"] == "floors" for row in c["layers"] for layer in row.split(" | ")}
    folders = {f"fedrsu.{p.name}" for p in entries if p.is_dir()}
    assert folders <= floors, folders - floors  # every folder is a floor of the layered contract
    for init in (ROOT / "fedrsu").rglob("__init__.py"):
        doc = init.read_text().lstrip()
        assert doc.startswith('"""') and len(doc.split('"""')[1].strip()) > 40, f"{init} says nothing of its job"


@pytest.mark.parametrize("module, wrong_import, contract_id", WRONG_IMPORTS)
def test_a_wrong_import_breaks_its_contract(tmp_path, module, wrong_import, contract_id):
    contract = contract_name(contract_id)
    project = copy_project(tmp_path)
    path = project / module
    path.write_text(path.read_text() + f"\n{wrong_import}  # deliberately wrong\n")
    out = lint(project)
    assert out.returncode != 0, out.stdout[-3000:]
    report = " ".join(out.stdout.split())  # import-linter wraps long contract names
    assert f"{contract} BROKEN".lower() in report.lower(), out.stdout[-3000:]
    importer = module.removesuffix(".py").replace("/", ".")
    assert f"{importer} -> " in report, out.stdout[-3000:]  # the offending import is named


BLOCKED = textwrap.dedent("""
    import sys

    class Block:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("open3d", "cv2", "pyarrow", "ray", "mlflow"):
                raise ImportError(f"{name} is blocked in this test")
            return None

    sys.meta_path.insert(0, Block())
    import fedrsu.config, fedrsu.runs.grid, fedrsu.fl.round, fedrsu.fl.algorithms, fedrsu.fl.quadratic, fedrsu.fl.experiment
    from fedrsu.runs.grid import load_grid
    grid = load_grid("sweeps/paper_gfl.yaml", preset="laptop")
    assert len(grid.trials()) > 1
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("open3d", "cv2", "pyarrow", "fedrsu"))
    assert not any(m.startswith(("fedrsu.data.sim", "fedrsu.data.rsusf", "fedrsu.rsu")) for m in loaded), loaded
    print(len([m for m in loaded if m.startswith("fedrsu")]), "fedrsu modules")
""")


def test_the_lower_floors_import_without_open3d_opencv_and_pyarrow():
    out = subprocess.run([sys.executable, "-c", BLOCKED], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "fedrsu modules" in out.stdout


def test_config_and_grid_load_without_torch():
    """``--dry-run``, the grid tests and the dashboards' config parsing pay for no tensor library."""
    probe = "import sys, fedrsu.config, fedrsu.runs.grid; print(sorted(m for m in ('torch', 'open3d', 'cv2', 'pyarrow') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]", out.stdout
