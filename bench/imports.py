"""Import closure of the core's entry modules: what `import fedrsu.X` loads, each in a fresh interpreter.

    python bench/imports.py                  # the table, then one JSON line
    python bench/imports.py fedrsu.config    # only these modules

For each module: how many fedrsu modules and how many modules in all the import loads, the
wall time of the import, and which heavy libraries came with it (torch, open3d, OpenCV,
pyarrow, Ray, MLflow). The layer contracts (pyproject.toml) keep the lower floors light.
"""
from __future__ import annotations

import json
import subprocess
import sys

MODULES = ("fedrsu.config", "fedrsu.runs.grid", "fedrsu.fl.algorithms", "fedrsu.fl.round", "fedrsu.fl.experiment",
           "fedrsu.rsu.client", "fedrsu.data.training.sources", "actors.client_actor")
HEAVY = ("torch", "open3d", "cv2", "pyarrow", "ray", "mlflow")
PROBE = """
import sys, time, json
t0 = time.perf_counter()
import {module}
dt = time.perf_counter() - t0
mods = list(sys.modules)
print(json.dumps({{"fedrsu": sum(m == "fedrsu" or m.startswith("fedrsu.") for m in mods), "all": len(mods),
                  "import_s": dt, "heavy": [h for h in {heavy!r} if h in sys.modules]}}))
"""


def closure(module: str) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE.format(module=module, heavy=HEAVY)], capture_output=True,
                         text=True, timeout=300)
    if out.returncode != 0:
        return {"error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"exit {out.returncode}"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str]) -> None:
    modules = argv or list(MODULES)
    rows = {m: closure(m) for m in modules}
    print(f"{'module':32} {'fedrsu mods':>11} {'all mods':>9} {'import s':>9}  heavy libraries loaded")
    for m, r in rows.items():
        if "error" in r:
            print(f"{m:32} {'error: ' + r['error']}")
            continue
        print(f"{m:32} {r['fedrsu']:>11} {r['all']:>9} {r['import_s']:>9.2f}  {', '.join(r['heavy']) or '-'}")
    print(json.dumps({"bench": "imports", **{f"{m}_fedrsu_modules": r.get("fedrsu") for m, r in rows.items()},
                      **{f"{m}_heavy": r.get("heavy") for m, r in rows.items()}}))


if __name__ == "__main__":
    main(sys.argv[1:])
