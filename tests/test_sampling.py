"""Test-cloud sampling: uniform, or FedRSU's tracked/untracked split (reference scene_flow.py)."""
from __future__ import annotations

import numpy as np
import pytest

from fedrsu.config import config_from_dict
from fedrsu.data.pairs import ScenePair
from fedrsu.data.training.batching import sample_pair, split_indices


def pair(n1: int, tracked1: int, n2: int, tracked2: int) -> ScenePair:
    rng = np.random.default_rng(0)
    m1, m2 = np.zeros(n1, bool), np.zeros(n2, bool)
    m1[:tracked1], m2[:tracked2] = True, True
    pc1 = rng.normal(size=(n1, 3)).astype(np.float32)
    pc1[m1, 2] += 100.0  # tracked points are recognisable by height
    pc2 = rng.normal(size=(n2, 3)).astype(np.float32)
    pc2[m2, 2] += 100.0
    flow = np.zeros((n1, 3), np.float32)
    flow[m1] = 1.0
    return ScenePair(pair_id="p", pc1=pc1, pc2=pc2, flow=flow, tracked1=m1, tracked2=m2)


def test_the_reference_split_draws_80_percent_from_tracked_points():
    p = pair(5000, 1000, 5000, 50)
    s = sample_pair(p, 1000, np.random.default_rng(1), tracked_share=0.8)
    centre = p.pc1.mean(0)
    tracked1 = (s["pc1"][:, 2] + centre[2]) > 50
    assert tracked1.sum() == 800 and s["tracked"].sum() == 800
    assert (s["flow"][tracked1] == 1.0).all() and (s["flow"][~tracked1] == 0.0).all()  # flow follows the points
    assert ((s["pc2"][:, 2] + centre[2]) > 50).sum() == 800  # pc2: tracked part with replacement (only 50 exist)


def test_too_few_tracked_points_are_all_taken_and_the_rest_is_untracked():
    p = pair(3000, 100, 3000, 100)
    idx = split_indices(p.tracked1, 1000, 0.8, np.random.default_rng(2), replace_tracked=False)
    assert len(idx) == 1000 and len(set(idx)) == 1000  # no point twice while there are enough
    assert p.tracked1[idx].sum() == 100


def test_uniform_sampling_is_the_default_and_pairs_without_masks_fall_back_to_it():
    p = pair(5000, 1000, 5000, 1000)
    s = sample_pair(p, 1000, np.random.default_rng(3))
    assert 120 < s["tracked"].sum() < 290  # ~20 % tracked, as in the cloud
    untracked = ScenePair(pair_id="q", pc1=p.pc1, pc2=p.pc2, flow=p.flow)
    assert sample_pair(untracked, 1000, np.random.default_rng(3), tracked_share=0.8)["pc1"].shape == (1000, 3)


@pytest.mark.parametrize("bad", [-0.1, 1.0, float("nan")])
def test_tracked_share_out_of_range_names_the_option(bad):
    with pytest.raises(ValueError, match="eval.tracked_share"):
        config_from_dict({"eval": {"tracked_share": bad}})


def test_ray_consistent_sampling_keeps_the_same_rays_in_both_clouds():
    from fedrsu.data.training.batching import ray_consistent_indices

    rng = np.random.default_rng(5)
    shared = rng.choice(100_000, 3000, replace=False)
    ray1 = np.concatenate([shared, rng.choice(np.arange(100_000, 110_000), 400, replace=False)]).astype(np.int32)
    ray2 = np.concatenate([shared, rng.choice(np.arange(110_000, 120_000), 300, replace=False)]).astype(np.int32)
    rng.shuffle(ray1), rng.shuffle(ray2)
    i1, i2 = ray_consistent_indices(ray1, ray2, 1024, np.random.default_rng(7))
    assert len(np.unique(i1)) == 1024 and len(np.unique(i2)) == 1024
    common = np.intersect1d(ray1[i1], ray2[i2])
    assert len(common) > 0.85 * 1024  # most sampled rays have their twin; independently drawn it would be ~30 %
    again = ray_consistent_indices(ray1, ray2, 1024, np.random.default_rng(8))
    assert len(np.intersect1d(ray1[again[0]], ray1[i1])) < 0.5 * 1024  # another draw, another subset
    small1, _ = ray_consistent_indices(ray1[:500], ray2, 1024, np.random.default_rng(9))
    assert len(small1) == 1024 and len(np.unique(small1)) == 500  # a small cloud is taken whole and padded


def test_sample_pair_uses_beam_indices_when_the_pair_has_them():
    rng = np.random.default_rng(0)
    pc = rng.normal(size=(4000, 3)).astype(np.float32)
    rays = rng.permutation(4000).astype(np.int32)
    p = ScenePair(pair_id="p", pc1=pc, pc2=pc[::-1].copy(), ray1=rays, ray2=rays[::-1].copy())
    s = sample_pair(p, 1000, np.random.default_rng(1))
    assert np.array_equal(np.sort(s["pc1"], axis=0), np.sort(s["pc2"], axis=0))  # a static scene: the same points
    p.ray1 = p.ray2 = None
    s = sample_pair(p, 1000, np.random.default_rng(1))
    assert not np.array_equal(np.sort(s["pc1"], axis=0), np.sort(s["pc2"], axis=0))
