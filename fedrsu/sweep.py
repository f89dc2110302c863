"""``python -m fedrsu.sweep``: run a grid of FL trials on Ray Tune, tracked in MLflow.

The CLI entry is the one module of ``fedrsu`` that imports Ray and MLflow (through the
``actors`` layer); the rest of the package stays importable without them.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m fedrsu.sweep", description=__doc__.splitlines()[0])
    p.add_argument("--grid", required=True, help="grid file, e.g. sweeps/smoke.yaml")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key for every trial (repeatable), e.g. --set fl.rounds=5")
    p.add_argument("--address", default=None, help="Ray cluster address (default: RAY_ADDRESS or a new local Ray)")
    p.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default: sqlite:///<project>/mlflow.db)")
    p.add_argument("--storage", default=None, help="Ray Tune storage path (default: <project>/ray_results; shared path on clusters)")
    p.add_argument("--project-dir", default=None, help="where the default MLflow store and results live (default: cwd)")
    p.add_argument("--max-concurrent", type=int, default=None, help="at most this many trials at once")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray started when no cluster is given")
    p.add_argument("--dry-run", action="store_true", help="print the expanded trials and their resources, run nothing")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from fedrsu.config import ConfigError
    from fedrsu.grid import load_grid

    try:
        grid = load_grid(args.grid, args.overrides)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from actors.resources import ResourceError
    from actors import sweep_driver

    try:
        if args.dry_run:
            import os

            cpus = [float(args.num_cpus or os.cpu_count() or 1)]
            print(sweep_driver.describe_dry_run(grid, cpus))
            return 0
        result = sweep_driver.run_sweep(
            args.grid, overrides=args.overrides, address=args.address, tracking_uri=args.tracking_uri,
            storage=args.storage, project_dir=args.project_dir, max_concurrent=args.max_concurrent, num_cpus=args.num_cpus,
        )
    except (ConfigError, ResourceError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from dashboards.tables import comparison_table

    print()
    print(comparison_table(result.tracking_uri, result.parent_run_id))
    print(f"\nsweep '{result.grid.name}': {result.num_trials} trials in {result.wall_s:.1f} s "
          f"(MLflow experiment '{result.grid.experiment}', parent run {result.parent_run_id})")
    uri = result.tracking_uri
    print(f"open the MLflow UI:  mlflow ui --backend-store-uri {uri} --host 127.0.0.1 --port 5000")
    if result.errors:
        print(f"{len(result.errors)} trial(s) failed:", file=sys.stderr)
        for e in result.errors:
            print(f"  {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
