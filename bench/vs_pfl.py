"""fedrsu against Apple's pfl-research (pfl 0.6.0, single-process ``SimulatedBackend``) on the same FedAvg workload.

The workload is ``bench/flower/workload.py``'s (17 synthetic RSU clients, FlowNet3D tiny, 512 points, 3 local
steps of Adam per round, 5 rounds, every client every round, one torch thread). pfl's harness
(``bench/pfl/run_pfl.py``) runs in its own venv, built here on first use under ``build/pfl-venv`` (torch 2.13.0
CPU first, then ``pfl==0.6.0``); it trains fedrsu's model on fedrsu's batches with fedrsu's loss and Adam, so
the per-step work is the same. Against it, fedrsu in three modes (``bench/flower/run_fedrsu.py``): hosted
(``runtime.clients_per_actor: auto``, one actor per core), the default (one actor per client) and in process
(no Ray). The four alternate within every repeat, one process at a time, each timed from launch to exit with
its process tree's peak RSS and PSS sampled; the machine's load average is read before each.

Start-up is launch to ready for round 1 (pfl: its training loop begins; fedrsu: the experiment and its client
actors are built); rounds 2-4 are the steady rounds (round 1 pays first-call costs, round 5 none of note).

    python bench/vs_pfl.py [--repeats 2] [--skip-micro] [--baseline TREE] [--modes hosted,default,inprocess]

``--baseline TREE``: a checkout of an earlier commit (``git worktree add`` or ``git archive`` into a folder):
its hosted and in-process runs join the alternation (``hosted@base``, ``inprocess@base``), so a change is
measured before and after under the same machine load. ``--modes``: the fedrsu modes that run (``inprocess``
always does: the weights are compared with it); leaving out ``default`` (about 75 s a run) makes a hosted
comparison take half the time.

The table, then the per-call weight handling micro-bench of a hosted client (``bench/tools/weight_io.py``),
then as the last line one JSON object with the ratios against pfl and the weight differences.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench" / "flower"))
sys.path.insert(0, str(REPO / "bench"))

from tools.harness import (FEDRSU_RUNTIME, Harness, check_baseline, ensure_venv, evaluate_seen,  # noqa: E402
                           fedrsu_harness, final_weights, load_average, max_abs_diff, median_of,
                           prepare_workload, run_alternated)

VENV = REPO / "build" / "pfl-venv"
WORK = REPO / "build" / "vs_pfl"
MODES = ("hosted", "default", "inprocess")
LABELS = {"pfl": "pfl 0.6.0", "hosted": "hosted auto", "default": "1 actor/client", "inprocess": "in process"}


def ensure_pfl_venv() -> Path:
    return ensure_venv(VENV, [["torch==2.13.0"], ["pfl==0.6.0"], FEDRSU_RUNTIME],
                       "torch 2.13.0 CPU first, then pfl==0.6.0")


def summary(runs: list[dict]) -> dict[str, float]:
    """Medians over a contender's runs."""
    return {"wall_s": median_of(runs, "wall_s"), "startup_s": median_of(runs, lambda r: r["t_ready"] - r["t_launch"]),
            "round1_s": median_of(runs, lambda r: r["rounds_s"][0]),
            "steady_round_s": median_of(runs, lambda r: statistics.mean(r["rounds_s"][1:4])),
            "rounds_s": median_of(runs, lambda r: sum(r["rounds_s"])),
            "peak_rss_mib": median_of(runs, "peak_mib"), "peak_pss_mib": median_of(runs, "peak_pss_mib"),
            "cpu_s": median_of(runs, "cpu_s"),
            "load": median_of(runs, "load")}


ROWS = (("wall_s", "launch to exit, s"), ("startup_s", "start-up (launch to round 1), s"), ("round1_s", "round 1, s"),
        ("steady_round_s", "rounds 2-4, mean, s"), ("rounds_s", "rounds 1-5, s"),
        ("peak_rss_mib", "peak RSS of process tree, MiB"), ("peak_pss_mib", "peak PSS of process tree, MiB"),
        ("cpu_s", "CPU s of process tree (whole run)"),
        ("load", "load average before, median"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2, help="runs of each contender, alternated (default 2)")
    ap.add_argument("--skip-micro", action="store_true", help="leave out the per-call weight handling micro-bench")
    ap.add_argument("--baseline", type=Path, help="an earlier checkout whose hosted and in-process runs join in")
    ap.add_argument("--modes", default=",".join(MODES), help=f"comma-separated fedrsu modes, of {', '.join(MODES)}")
    args = ap.parse_args()
    modes = tuple(m for m in MODES if m in args.modes.split(",") or m == "inprocess")
    if bad := sorted(set(args.modes.split(",")) - set(MODES)):
        ap.error(f"--modes: unknown {bad}; known: {', '.join(MODES)}")
    if args.repeats < 1:
        ap.error("--repeats must be at least 1")
    check_baseline(ap, args.baseline)
    pfl_python = ensure_pfl_venv()
    env, cfg = prepare_workload(WORK)
    mode_arg = {"hosted": "auto", "default": "1", "inprocess": "inprocess"}
    harnesses = {"pfl": Harness(lambda out: [str(pfl_python), "bench/pfl/run_pfl.py", str(out)], env),
                 **{m: fedrsu_harness(mode_arg[m], env) for m in modes}}
    if args.baseline is not None:
        for mode in [m for m in ("hosted", "inprocess") if m in modes]:
            harnesses[f"{mode}@base"] = fedrsu_harness(mode_arg[mode], env, args.baseline)
            LABELS[f"{mode}@base"] = f"{LABELS[mode]} (base)"

    def line(name: str, rep: int, r: dict) -> str:
        return (f"  {name:<9} run {rep + 1}: {r['wall_s']:6.1f} s launch to exit, start-up "
                f"{r['t_ready'] - r['t_launch']:5.2f} s, rounds {[round(x, 2) for x in r['rounds_s']]}, "
                f"peak RSS {r['peak_mib']:.0f} MiB, CPU {r['cpu_s']:.1f} s, load {r['load']:.2f}")

    results = run_alternated(harnesses, args.repeats, WORK, line)
    finals = final_weights(results)
    federated = results["pfl"][-1]["federated_keys"]  # float weights and buffers pfl averages
    diff_pfl = {m: max_abs_diff(finals["pfl"], finals[m], federated) for m in modes}
    diff_inprocess = {m: max_abs_diff(finals["inprocess"], finals[m]) for m in harnesses if m not in ("pfl", "inprocess")}
    metrics = {n: evaluate_seen(p) for n, p in finals.items()}
    s = {n: summary(r) for n, r in results.items()}
    print(f"\nFedAvg, {len(cfg.data.clients)} clients, {cfg.fl.rounds} rounds, FlowNet3D {cfg.model.preset}, "
          f"{cfg.data.num_points} points, {os.cpu_count()} cores; medians of {args.repeats} alternated runs each")
    print(f"  {'':<33}" + "".join(f"{LABELS[n]:>19}" for n in harnesses) + "".join(f"{m + '/pfl':>15}" for m in modes))
    for key, label in ROWS:
        cells = "".join(f"{s[n][key]:19.2f}" for n in harnesses)
        ratios = "".join(f"{s[m][key] / s['pfl'][key]:15.3f}" for m in modes) if key != "load" else ""
        print(f"  {label:<33}{cells}{ratios}")
    for m in [m for m in modes if f"{m}@base" in harnesses]:
        print(f"  {m} now / base: " + ", ".join(f"{label.split(',')[0]} {s[m][key] / s[m + '@base'][key]:.3f}"
                                                for key, label in ROWS if key != "load"))
    for n in harnesses:
        print(f"  final seen metrics {n:<14} {metrics[n]}")
    print("  max |weight difference| to pfl (its federated keys): "
          + ", ".join(f"{m} {diff_pfl[m]:.3g}" for m in modes)
          + "; to fedrsu in process (all keys): " + ", ".join(f"{m} {d:.3g}" for m, d in diff_inprocess.items()))
    micro = {} if args.skip_micro else micro_bench()
    ratio = lambda m, key: round(s[m][key] / s["pfl"][key], 3)  # noqa: E731
    print(json.dumps({
        "bench": "vs_pfl", "repeats": args.repeats,
        **{f"{m}_{what}_ratio": ratio(m, key) for m in modes for what, key in
           (("wall", "wall_s"), ("startup", "startup_s"), ("steady_round", "steady_round_s"),
            ("rounds", "rounds_s"), ("peak_rss", "peak_rss_mib"), ("peak_pss", "peak_pss_mib"), ("cpu", "cpu_s"))},
        **{f"{n.replace('@', '_')}_{what}": round(s[n][key], 2) for n in harnesses for what, key in
           (("wall_s", "wall_s"), ("startup_s", "startup_s"), ("steady_round_s", "steady_round_s"),
            ("peak_rss_mib", "peak_rss_mib"))},
        **{f"{m}_max_weight_diff_to_pfl": diff_pfl[m] for m in modes},
        **{f"{m.replace('@', '_')}_max_weight_diff_to_inprocess": d for m, d in diff_inprocess.items()},
        **{f"seen_epe3d_{n.replace('@', '_')}": metrics[n].get("seen/epe3d") for n in harnesses},
        **{f"{m}_{what}_vs_base": round(s[m][key] / s[f"{m}@base"][key], 3) for m in modes if f"{m}@base" in harnesses
           for what, key in (("wall", "wall_s"), ("startup", "startup_s"), ("steady_round", "steady_round_s"),
                             ("peak_rss", "peak_rss_mib"), ("cpu", "cpu_s"))},
        "load_median": round(statistics.median(r["load"] for rs in results.values() for r in rs), 2),
        "load_end": load_average(), **micro,
    }))


def micro_bench() -> dict[str, float]:
    """The weight handling of one hosted client's ``fit`` (load the received weights, export the update), timed."""
    from tools.weight_io import weight_io_bench

    out = weight_io_bench()
    print(f"  weight handling per fit call (load + export, {out['weight_io_tensors']} tensors, "
          f"{out['weight_io_bytes'] / 1024:.0f} KiB): {out['weight_io_us']:.0f} us, before issue 33 "
          f"{out['weight_io_us_before']:.0f} us (medians of {out['weight_io_calls']} alternated calls)")
    return out


if __name__ == "__main__":
    main()
