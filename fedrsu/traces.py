"""``python -m fedrsu.traces``: availability and bandwidth traces for ``fl.stragglers.trace`` (the format and its
semantics: :mod:`fedrsu.fl.traces`).

* ``import-fedscale --behave FILE [--capacity FILE] --out trace.csv``: FedScale's ``client_behave_trace`` (and
  ``client_device_capacity``) pickles as a trace of population ids ``pop/<client:05d>``, read with an unpickler
  that refuses anything but plain dicts, lists, numbers and strings.
* ``show TRACE``: what a trace holds: targets, horizon, on-line share and bandwidth rows per target.

Bad input is one ``error: ...`` line and exit status 2 (:mod:`fedrsu.common.cli_errors`).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fedrsu.common.cli_errors import UsageError, run_cli
from fedrsu.common.cli_options import check_numeric_options
from fedrsu.fl.traces import from_fedscale, load_plain_pickle, read_trace, write_trace


NUMERIC_OPTIONS = {"--limit": ("[1, 1000000]", int)}  # the config's one rule for numbers (fedrsu.common.cli_options)


def _import_fedscale(args: argparse.Namespace) -> int:
    behave = load_plain_pickle(args.behave)
    capacity = load_plain_pickle(args.capacity) if args.capacity else None
    if not isinstance(behave, dict) or (capacity is not None and not isinstance(capacity, dict)):
        raise UsageError("a FedScale trace is a pickled dict of clients", f"--behave {args.behave}",
                         "give client_behave_trace (and client_device_capacity) from FedScale's benchmark data")
    trace = from_fedscale(behave, capacity, str(args.behave))
    out = Path(args.out)
    if out.suffix != ".csv":
        raise UsageError("the trace is written as CSV", f"--out {args.out}", "give a path ending in .csv")
    write_trace(trace, out)
    print(f"{len(trace.series)} clients, horizon {trace.horizon_s:.0f} s -> {out} "
          f"(fl.stragglers.trace: {out.resolve()})")
    return 0


def _show(args: argparse.Namespace) -> int:
    trace = read_trace(args.trace)
    print(f"{args.trace}: {len(trace.series)} targets, horizon {trace.horizon_s:.0f} s (repeats after it)")
    for target in sorted(trace.series)[: args.limit]:
        kinds = trace.series[target]
        on = kinds.get("online")
        share = f"{sum(b - a for a, b in zip(on.starts, on.ends)) / trace.horizon_s:.1%} on line" if on else "no availability rows"
        bw = ", ".join(f"{k}: {len(kinds[k].starts)} intervals" for k in ("up_mbps", "down_mbps") if k in kinds)
        print(f"  {target:<24} {share}" + (f"; {bw}" if bw else ""))
    if len(trace.series) > args.limit:
        print(f"  ... and {len(trace.series) - args.limit} more (--limit)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m fedrsu.traces", description=__doc__.split("\n\n")[0])
    ap.add_argument("--verbose", action="store_true", help="tracebacks on errors")
    sub = ap.add_subparsers(dest="command", required=True)
    imp = sub.add_parser("import-fedscale", help="FedScale's client_behave_trace (+ device capacity) -> a trace CSV")
    imp.add_argument("--behave", required=True, help="FedScale's client_behave_trace pickle")
    imp.add_argument("--capacity", help="FedScale's client_device_capacity pickle (bandwidth)")
    imp.add_argument("--out", required=True, help="the trace CSV to write")
    imp.set_defaults(run=_import_fedscale)
    show = sub.add_parser("show", help="what a trace CSV holds")
    show.add_argument("trace")
    show.add_argument("--limit", type=int, default=20)
    show.set_defaults(run=_show)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    def body() -> int:
        check_numeric_options(args, NUMERIC_OPTIONS)
        return args.run(args)

    return run_cli(body, verbose=args.verbose)


if __name__ == "__main__":
    sys.exit(main())
