"""``python -m fedrsu.sweep``: run a grid of FL trials on Ray Tune, tracked in MLflow.

The CLI entry is the one module of ``fedrsu`` that imports Ray and MLflow (through the
``actors`` layer); the rest of the package stays importable without them.
"""
from __future__ import annotations

import argparse
import sys

from fedrsu.config import SEED_RANGE
from fedrsu.runs.grid import DEFAULT_MAX_TRIALS

EPILOG = """\
examples:
  python -m fedrsu.sweep --grid sweeps/smoke.yaml
  python -m fedrsu.sweep --grid sweeps/smoke.yaml --register-model fedrsu-smoke   # then models:/fedrsu-smoke/1
  python -m fedrsu.sweep --grid sweeps/paper_gfl.yaml --preset laptop --set seed=0 --dry-run
  python -m fedrsu.sweep --grid sweeps/paper_gfl.yaml --preset laptop --resume     # after Ctrl+C
  python -m fedrsu.sweep --grid sweeps/paper_gfl.yaml --preset paper --dry-run --cluster-cpus 16,16 --cluster-gpus 1,1
  ray job submit --address http://127.0.0.1:8265 --working-dir . -- python -m fedrsu.sweep \\
      --grid sweeps/paper_gfl.yaml --tracking-uri http://HEAD_IP:5000 --storage /shared/ray_results

grid files live in sweeps/ (smoke, paper_gfl, paper_pfl, backbones, multimodal, vehicles); scale
presets in sweeps/presets/ (smoke, laptop, paper). Interrupt a sweep with Ctrl+C (once: Tune saves
its state) and rerun the same command with --resume: finished trials are skipped, unfinished ones
continue from their last round checkpoint, and they log into the same MLflow runs.
exit status: 0 all trials finished, 1 some trial failed (one line each: its reason, its MLflow run and
its error.txt) or an internal error, 2 bad grid/option/resources, 130 interrupted.
"""


def _count_list(text: str, what: str) -> list[float]:
    """``64,64`` -> ``[64.0, 64.0]``; the counts' range is checked with the other numeric options."""
    try:
        counts = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        counts = []
    if not counts:
        raise argparse.ArgumentTypeError(f"expected comma-separated {what} counts per node, e.g. 64,64; got {text!r}")
    return counts


def _cpu_list(text: str) -> list[float]:
    return _count_list(text, "CPU")


def _gpu_list(text: str) -> list[float]:
    return _count_list(text, "GPU")


# every numeric option and its range (fedrsu.common.cli_options: the config's one rule for numbers)
NUMERIC_OPTIONS = {
    "--then-seeds": (SEED_RANGE, int),
    "--max-trials": ("[1, 1000000]", int),
    "--cluster-cpus": ("(0, 100000]", float),
    "--cluster-gpus": ("[0, 10000]", float),
    "--num-cpus": ("[1, 100000]", int),
    "--max-concurrent": ("[1, 100000]", int),
    "--max-failures": ("[-1, 1000]", int),
    "--progress-interval": ("[1, 86400]", float),
    "--tune-verbose": ("[0, 2]", int),
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m fedrsu.sweep", description=__doc__.splitlines()[0], epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_argument_group("what to run")
    g.add_argument("--grid", required=True, help="grid file, e.g. sweeps/smoke.yaml")
    g.add_argument("--preset", default=None, metavar="NAME",
                   help="scale preset replacing the grid's 'preset:' (sweeps/presets/NAME.yaml: smoke, laptop, paper) or a .yaml path")
    g.add_argument("--set", dest="overrides", action="append", default=None, metavar="KEY=VALUE",
                   help="override a config key for every trial (repeatable; the value is YAML), e.g. --set fl.rounds=5; "
                        "on a grid axis it replaces the axis, e.g. --set seed=0")
    g.add_argument("--then-seeds", type=_seed_list, default=None, metavar="S,S,...",
                   help="a grid with a search: section: rerun each grid point's best configuration with these seeds and every "
                        "round, as child runs of the same parent (default: the grid's then: seeds, if any)")
    g.add_argument("--max-trials", type=int, default=DEFAULT_MAX_TRIALS, metavar="N",
                   help=f"refuse a grid that expands to more than N trials, before expanding it (default {DEFAULT_MAX_TRIALS:,})")
    g.add_argument("--dry-run", action="store_true", help="print the expanded trials and the resources each reserves, run nothing")
    g.add_argument("--cluster-cpus", type=_cpu_list, default=None, metavar="N,N,...",
                   help="with --dry-run: plan for nodes with these CPU counts (default: --num-cpus or this machine)")
    g.add_argument("--cluster-gpus", type=_gpu_list, default=None, metavar="N,N,...",
                   help="with --dry-run and --cluster-cpus: the GPUs of the same nodes, one count per node, e.g. "
                        "--cluster-cpus 16,16 --cluster-gpus 1,1 (default: none)")
    r = p.add_argument_group("where it runs")
    r.add_argument("--address", default=None, help="Ray cluster address (default: RAY_ADDRESS, else a new local Ray)")
    r.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray started when no cluster is given")
    r.add_argument("--allow-unauthenticated-ray", action="store_true",
                   help="let the local Ray start with RAY_AUTH_MODE=disabled (default: refused, exit 2: without its token "
                        "authentication anyone who reaches Ray's ports can run code on this machine)")
    r.add_argument("--max-concurrent", type=int, default=None, metavar="N",
                   help="at most N trials at once (default: as many as the cluster holds; each trial reserves all its actors)")
    r.add_argument("--max-failures", type=int, default=1, metavar="N",
                   help="restart a failed trial from its last checkpoint up to N times (default 1; -1 = forever)")
    r.add_argument("--resume", nargs="?", const=True, default=False, metavar="SWEEP_DIR|URI",
                   help="continue the latest interrupted sweep of this grid (or the Tune directory given): finished trials "
                        "are skipped, unfinished ones continue from their last checkpoint, no MLflow run is duplicated")
    t = p.add_argument_group("where results go")
    t.add_argument("--tracking-uri", default=None,
                   help="MLflow tracking URI (default: sqlite:///<project>/mlflow.db; on a cluster http://HEAD_IP:5000)")
    t.add_argument("--storage", default=None, metavar="PATH|URI",
                   help="Ray Tune storage and the sweep's state file: a local path (default: <project>/ray_results; a path "
                        "all nodes share on clusters) or a URI of pyarrow's filesystems: s3://bucket/prefix, gs://..., "
                        "file://... (S3 credentials and endpoint from AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY/AWS_ENDPOINT_URL_S3)")
    t.add_argument("--project-dir", default=None, help="where the default MLflow store and results live (default: cwd)")
    t.add_argument("--register-model", default=None, metavar="NAME",
                   help="register each trial's final global model as a new version of this MLflow registered model "
                        "(tagged with the trial's algorithm, seed and run id; load it as models:/NAME/<version>)")
    o = p.add_argument_group("output")
    o.add_argument("--progress-interval", type=float, default=10.0, metavar="S",
                   help="print trials done/running/pending and each running trial's round and metrics every S seconds (default 10)")
    o.add_argument("--verbose", action="store_true",
                   help="print the traceback of an error (default: one 'error:' line), and the actors' lines (the server's "
                        "rounds, Ray's checkpoints), Ray's and MLflow's INFO lines (default: fedrsu's progress and tables only)")
    o.add_argument("--tune-verbose", type=int, choices=(0, 1, 2), default=0, help="Ray Tune's own output level (default 0)")
    o.add_argument("--tune-loggers", action="store_true",
                   help="let Tune write its CSV and TensorBoard files per trial too (default: only result.json; MLflow has the metrics)")
    return p


def _local_gpus() -> float:
    """GPUs this machine shows torch (what a local Ray would detect)."""
    import torch

    return float(torch.cuda.device_count()) if torch.cuda.is_available() else 0.0


def _seed_list(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        seeds = ()
    if not seeds:
        raise argparse.ArgumentTypeError(f"expected comma-separated seeds (e.g. 0,1,2), got {text!r}")
    return seeds


def _dry_run(args, grid) -> str:
    """The dry run's plan for the nodes of --cluster-cpus/--cluster-gpus, of --address, or of this machine."""
    import os

    from actors import sweep_driver

    sweep_driver.preflight(grid)  # the data every trial needs, before anything connects
    memory = None  # known only from a running cluster
    if args.cluster_cpus:
        cpus = args.cluster_cpus
        gpus = args.cluster_gpus or [0.0] * len(cpus)
    elif args.address:
        import ray

        from actors.launch import node_cpus, node_gpus, node_memory

        ray.init(address=args.address)
        cpus, gpus, memory = node_cpus(), node_gpus(), node_memory()
        ray.shutdown()
    else:
        cpus, gpus = [float(args.num_cpus or os.cpu_count() or 1)], [_local_gpus()]
    return sweep_driver.describe_dry_run(grid, cpus, gpus, memory, check_data=False)


def _check_cluster_options(parser: argparse.ArgumentParser, args) -> None:
    if args.cluster_gpus is None:
        return
    if not args.cluster_cpus:
        parser.error("--cluster-gpus needs --cluster-cpus (one CPU count per node, in the same order)")
    if len(args.cluster_gpus) != len(args.cluster_cpus):
        parser.error(f"--cluster-gpus names {len(args.cluster_gpus)} nodes but --cluster-cpus {len(args.cluster_cpus)}; "
                     "give one GPU count per node, in the same order (0 for a node without GPUs)")


def main(argv: list[str] | None = None) -> int:
    """Parse, then run; every error is one ``error:`` line (exit 2 for bad input, 1 for a bug,
    130 for Ctrl+C), with the traceback only under ``--verbose`` (:mod:`fedrsu.common.cli_errors`)."""
    from fedrsu.common.cli_errors import run_cli

    parser = build_parser()
    args = parser.parse_args(argv)
    _check_cluster_options(parser, args)
    return run_cli(lambda: _run(args), verbose=args.verbose)


def _record_on_parent_run(result, table: str) -> None:
    """The parent run keeps the comparison table, the sweep's summary metrics and its report as artifacts
    (``actors.tracking.log_sweep_results``); a failure here only warns: the trials' runs are already complete."""
    import tempfile

    from actors.tracking import log_sweep_results
    from dashboards.report import build_report

    summary = {"grid": result.grid.name, "num_trials": result.num_trials, "finished": result.finished, "wall_s": result.wall_s,
               "errors": [str(e) for e in result.errors], "interrupted": result.interrupted, "tune_path": str(result.path)}
    with tempfile.TemporaryDirectory() as tmp:
        try:
            build_report(result.tracking_uri, [result.grid.experiment], tmp, sweep=result.parent_run_id, flow=False)
        except Exception as exc:  # noqa: BLE001 - e.g. no trial finished: the parent run gets the rest
            print(f"note: the parent run gets no report ({type(exc).__name__}: {exc})", file=sys.stderr)
        try:
            log_sweep_results(result.tracking_uri, result.parent_run_id, table, summary, tmp)
        except Exception as exc:  # noqa: BLE001
            print(f"note: could not record the sweep's results on its parent run ({type(exc).__name__}: {exc})", file=sys.stderr)


def _run(args) -> int:
    from fedrsu.common.cli_options import check_numeric_options
    from fedrsu.runs.grid import load_grid

    check_numeric_options(args, NUMERIC_OPTIONS)
    from actors import sweep_driver

    if args.dry_run or not args.resume:  # a resume rebuilds its grid from the sweep's record (actors.resume)
        grid = load_grid(args.grid, args.overrides or (), args.preset, args.max_trials)
        if grid.dropped_note():  # grid points that would repeat another trial exactly
            print(grid.dropped_note())
        if args.dry_run:
            print(_dry_run(args, grid))
            return 0
    result = sweep_driver.run_sweep(
        args.grid, overrides=args.overrides, preset=args.preset, address=args.address,
        tracking_uri=args.tracking_uri, storage=args.storage, project_dir=args.project_dir,
        max_concurrent=args.max_concurrent, max_failures=args.max_failures, num_cpus=args.num_cpus,
        resume=args.resume, progress_interval_s=args.progress_interval, max_trials=args.max_trials,
        register_model=args.register_model, verbose=args.tune_verbose,
        console_verbose=args.verbose, tune_loggers=args.tune_loggers, then_seeds=args.then_seeds,
        allow_unauthenticated_ray=args.allow_unauthenticated_ray,
    )
    from dashboards.tables import comparison_table

    table = comparison_table(result.tracking_uri, result.parent_run_id)
    print()
    print(table)
    _record_on_parent_run(result, table)
    print(f"\nsweep '{result.grid.name}': {result.finished}/{result.num_trials} trials finished in {result.wall_s:.1f} s "
          f"(MLflow experiment '{result.grid.experiment}', parent run {result.parent_run_id}; Tune state {result.path})")
    uri = result.tracking_uri
    from fedrsu.common import tracking_schema as S

    print(f"open the MLflow UI:  mlflow ui --backend-store-uri {uri} --host 127.0.0.1 --port 5000, then "
          f"http://127.0.0.1:5000/{S.ui_runs_path(result.experiment_id, S.ui_view_key(result.grid.name))}")
    print(f"build the report:    python -m dashboards.report --experiment {result.grid.experiment} --tracking-uri {uri} "
          f"--out reports/{result.grid.name}")
    if args.register_model:
        print(f"registered models:   models:/{args.register_model}/<version> (one version per finished trial; "
              f"mlflow.pyfunc.load_model(...).predict({{'pc1': ..., 'pc2': ...}}) -> flow)")
    if result.interrupted:
        from pathlib import Path

        print(f"interrupted: rerun with --resume to continue, from any directory: python -m fedrsu.sweep --grid "
              f"{Path(args.grid).resolve()} --resume {result.path}", file=sys.stderr)
        return 130
    if result.errors:
        hint = "" if args.verbose else " (--verbose prints each traceback as it happens)"
        print(f"{len(result.errors)} trial(s) failed{hint}:", file=sys.stderr)
        for e in result.errors:  # one line each: the reason, the trial's MLflow run and its error.txt
            print(f"  {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
