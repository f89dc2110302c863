"""``python -m fedrsu.data {convert,synth,stats}``: RSU-SF shards and their statistics.

* ``convert --src ROOT --dst DIR``: released RSU-SF tree -> shards (resumable: a rerun redoes only
  the chunks whose sources, options or converter version changed, and says why).
* ``synth --profile default [--out DIR]``: the synthetic RSU-SF in parallel (default: into the
  cache that ``data.source: synthetic`` reads), then its statistics.
* ``stats --shards DIR [--out DIR]``: the data-property statistics (paper `fig:data`) of any shard root.

Bad input (an option, a path, a shard) is one ``error: ...`` line and exit status 2, checked before
anything is written; any other error is one ``error: internal error: ...`` line and exit status 1;
``--verbose`` adds the traceback (:mod:`fedrsu.common.cli_errors`).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from fedrsu.catalog import ALL_CLIENT_IDS, BY_ID
from fedrsu.common.cli_errors import UsageError, check_in_dir, check_out_dir, run_cli
from fedrsu.common.cli_options import check_numeric_options
from fedrsu.config import SEED_RANGE
from fedrsu.data.optical_flow import DEFAULT_ALPHA
from fedrsu.data.sim.synthetic import SIZES


# every numeric option and its range (fedrsu.common.cli_options: the config's one rule for numbers)
NUMERIC_OPTIONS = {"--alpha": ("(0, 1000]", float), "--seed": (SEED_RANGE, int), "--workers": ("[1, 1024]", int)}


def _clients(text: str | None) -> list[str]:
    if text is None:
        return list(ALL_CLIENT_IDS)
    ids = [c.strip() for c in text.split(",") if c.strip()]
    if not ids:
        raise UsageError("no client ids given", f"--clients '{text}'", "give comma-separated client ids, or leave "
                         f"--clients out for all {len(ALL_CLIENT_IDS)}")
    for cid in ids:
        if cid not in BY_ID:
            raise UsageError(f"unknown RSU-SF client '{cid}'", f"--clients '{text}'",
                             f"known: {', '.join(ALL_CLIENT_IDS)}")
    return ids


def _print_stats(root: Path, out: Path) -> None:
    from fedrsu.data.training.statistics import write_statistics

    paths = write_statistics(root, out)
    print(paths["table"].read_text())
    print("statistics: " + ", ".join(str(p) for p in paths.values()))


def cmd_convert(args: argparse.Namespace) -> int:
    from fedrsu.data.rsusf.convert import STAGING, ConvertOptionError, convert, format_report

    try:
        report = convert(args.src, args.dst, dataset=args.dataset, camera=args.camera, alpha=args.alpha,
                         progress=not args.quiet, rehash=args.rehash)
    except ConvertOptionError as exc:  # checked before anything is written
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted: finished chunks are kept under {Path(args.dst) / STAGING}; "
              "rerun the same command to resume", file=sys.stderr)
        return 130
    except OSError as exc:
        print(f"error: converting into '{args.dst}' failed: {exc}; free space or fix permissions, then rerun "
              "(finished chunks are kept)", file=sys.stderr)
        return 1
    print(format_report(report))
    if not report.splits or all(r.status == "empty" for r in report.splits):  # bad input: a tree without samples
        print(f"error: no RSU-SF samples converted from --src '{args.src}' (give the RSU-SF root: Dair-V2X/, LUMPI/, "
              "IPS300+/, Campus/, ...; or one dataset's root with --dataset)", file=sys.stderr)
        return 2
    skipped = report.all_skipped()
    if args.strict and skipped:
        print(f"error: --strict: {len(skipped)} source entr{'ies' if len(skipped) > 1 else 'y'} skipped (the first: "
              f"{skipped[0][0]}: {skipped[0][1]}; the report above lists them all)", file=sys.stderr)
        return 2
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    from fedrsu.data.sim.generate import generate_many, jobs_for
    from fedrsu.data.progress import Progress

    out = check_out_dir(Path(args.out) if args.out else _cache_root(args.profile, args.seed), "--out")
    jobs = jobs_for(_clients(args.clients), args.profile, args.seed, out)
    todo = [j for j in jobs if args.force or not j.path.exists()]
    start = time.perf_counter()
    with Progress(sum(j.n_pairs for j in todo), f"synth {args.profile} -> {out}", unit="pairs") as bar:
        results = generate_many(todo, args.workers, skip_existing=False, on_done=lambda r: bar.advance(r.job.n_pairs))
    wall = time.perf_counter() - start
    pairs = sum(r.job.n_pairs for r in results)
    print(f"{len(results)} shards, {pairs} pairs in {wall:.1f} s ({pairs / max(wall, 1e-9):.1f} pairs/s); "
          f"{len(jobs) - len(todo)} shards already there")
    if not args.no_stats:
        _print_stats(out, out / "stats")
    return 0


def _cache_root(size: str, seed: int) -> Path:
    from fedrsu.config import DataConfig
    from fedrsu.data.training.sources import synthetic_root

    return synthetic_root(DataConfig(synthetic_size=size, seed=seed))


def cmd_stats(args: argparse.Namespace) -> int:
    from fedrsu.catalog import CLIENTS
    from fedrsu.data.shards import SPLITS, shard_path

    root = check_in_dir(args.shards, "--shards", "give a shard root written by 'convert' or 'synth'")
    if not any(shard_path(root, c.client_id, split).exists() for c in CLIENTS for split in SPLITS):
        raise UsageError("no shards (<client>/<split>.parquet) found", f"--shards '{root}'",
                         "give a shard root written by 'convert' or 'synth'")
    _print_stats(root, check_out_dir(Path(args.out) if args.out else root / "stats", "--out"))
    return 0


VERBOSE_HELP = "print the traceback of an error"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m fedrsu.data", description=__doc__.split("\n")[0])
    p.add_argument("--verbose", action="store_true", help=VERBOSE_HELP)
    common = argparse.ArgumentParser(add_help=False)  # --verbose after the subcommand too
    common.add_argument("--verbose", action="store_true", default=argparse.SUPPRESS, help=VERBOSE_HELP)
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("convert", parents=[common], help="convert a released RSU-SF tree into shards")
    c.add_argument("--src", required=True, help="RSU-SF root (Dair-V2X/, LUMPI/, IPS300+/, Campus/, ...)")
    c.add_argument("--dst", required=True, help="shard root to write (data.shard_dir)")
    c.add_argument("--dataset", default=None, help="SRC is this one dataset's root (dair_v2x, lumpi, ips300, campus, vehicle)")
    c.add_argument("--camera", choices=("prefer", "ignore"), default="prefer", help="use train_cam instead of train")
    c.add_argument("--alpha", type=float, default=DEFAULT_ALPHA,
                   help="static probability exp(-alpha*|optical flow|); a finite number > 0")
    c.add_argument("--rehash", action="store_true",
                   help="digest every source on a rerun, even where size and mtime are unchanged")
    c.add_argument("--strict", action="store_true", help="exit with status 2 when any file was skipped")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=cmd_convert)
    s = sub.add_parser("synth", parents=[common], help="generate the synthetic RSU-SF")
    s.add_argument("--profile", choices=sorted(SIZES), default="default", help="size preset")
    s.add_argument("--out", default=None, help="shard root (default: the synthetic cache of this size and seed)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--clients", default=None, help="comma-separated client ids (default: all 21)")
    s.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    s.add_argument("--force", action="store_true", help="regenerate existing shards")
    s.add_argument("--no-stats", action="store_true", help="skip the statistics")
    s.set_defaults(func=cmd_synth)
    t = sub.add_parser("stats", parents=[common], help="statistics of a shard root (table + plots like the paper's data-property figure)")
    t.add_argument("--shards", required=True)
    t.add_argument("--out", default=None, help="output directory (default: SHARDS/stats)")
    t.set_defaults(func=cmd_stats)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        check_numeric_options(args, NUMERIC_OPTIONS)
        return args.func(args)

    return run_cli(body, verbose=args.verbose)


if __name__ == "__main__":
    sys.exit(main())
