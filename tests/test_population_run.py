"""The CI check of issue 19: a 200-client population runs two rounds at 10 % participation in process,
with over-selection and unavailable RSUs, and only the clients it asks to train (plus its evaluation subset)
ever get a shard."""
import time

import numpy as np

from fedrsu.config import config_from_dict
from fedrsu.runs.in_process import in_process_experiment


def test_a_200_client_population_runs_two_rounds_and_generates_only_what_it_uses(tmp_path):
    cfg = config_from_dict({
        "data": {"cache_dir": str(tmp_path), "num_points": 128,
                 "population": {"count": 200, "unseen": 1, "eval_clients": 5}},
        "model": {"preset": "tiny"}, "train": {"batch_size": 2},
        "fl": {"algorithm": "fedavg", "rounds": 2, "participation": 0.1,
               # over-select 30 %, 20 % of the RSUs unreachable: the round keeps at most 20 of the 26 sampled
               "stragglers": {"policy": "overselect", "default_profile": "rural"}},
        "runtime": {"torch_threads": 1}})
    start = time.perf_counter()
    exp = in_process_experiment(cfg)
    built = time.perf_counter() - start
    hist = exp.run()
    print(f"\n200-client population: built in {built:.1f} s, 2 rounds in {time.perf_counter() - start - built:.1f} s")
    trained = {c for m in hist for c in m["participants"]["asked"]}
    assert all(m["participation/sampled"] == 26 and m["participation/dropped"] >= 6 for m in hist)
    assert 20 < len(trained) <= 40
    for key in ("seen/epe3d", "unseen/epe3d", "train/loss"):
        assert np.isfinite(hist[-1][key]), key
    by_split = {"train": set(), "test": set()}
    for path in tmp_path.rglob("*.arrow"):
        by_split["train" if path.stem.rsplit("-", 1)[1].startswith("train") else "test"].add(
            "/".join(path.parent.parts[-2:]))
    assert by_split["train"] == trained  # nothing for the clients never asked to train (unsampled, over-selected, away)
    assert by_split["test"] == set(exp.plan.seen) | set(exp.plan.unseen) and len(exp.plan.seen) == 5
