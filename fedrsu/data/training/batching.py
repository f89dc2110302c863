"""Point sampling and batching of scene-flow pairs into tensors."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np
import torch

from fedrsu.data.pairs import ScenePair


@dataclass
class Batch:
    """A batch of sampled pairs, each centred on its pc1 centroid (flow is unchanged)."""

    pc1: torch.Tensor  # (B, N, 3)
    pc2: torch.Tensor  # (B, N, 3)
    flow: torch.Tensor | None = None  # (B, N, 3) ground truth
    static_prob: torch.Tensor | None = None  # (B, N) in [0, 1]; 1 where not valid
    static_valid: torch.Tensor | None = None  # (B, N) bool
    tracked: torch.Tensor | None = None  # (B, N) bool

    @property
    def size(self) -> int:
        return self.pc1.shape[0]

    def to(self, device: torch.device) -> "Batch":
        """This batch on ``device``. To a GPU the host tensors are pinned first and copied
        without blocking, so the copy overlaps the previous step's kernels."""
        if device.type == "cpu":
            return self
        gpu = device.type == "cuda"

        def move(t: torch.Tensor | None) -> torch.Tensor | None:
            if t is None:
                return None
            return (t.pin_memory() if gpu else t).to(device, non_blocking=gpu)

        return Batch(pc1=move(self.pc1), pc2=move(self.pc2), flow=move(self.flow), static_prob=move(self.static_prob),
                     static_valid=move(self.static_valid), tracked=move(self.tracked))


def sample_indices(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """``k`` indices into ``n`` points: without replacement, padded by resampling when n < k."""
    if n >= k:
        return rng.choice(n, k, replace=False)
    return np.concatenate([rng.permutation(n), rng.choice(n, k - n, replace=True)])


def split_indices(mask: np.ndarray, k: int, share: float, rng: np.random.Generator, replace_tracked: bool) -> np.ndarray:
    """``k`` indices of which ``int(k * share)`` come from ``mask`` (the tracked points) and the
    rest from the other points: the FedRSU reference code's test sampler (``datasets/scene_flow.py``;
    the paper does not describe it).

    Without enough tracked points all of them are taken and the untracked part grows; the
    untracked part is drawn without replacement while it can be. ``replace_tracked`` draws the
    tracked part with replacement (the reference does so for pc2)."""
    tracked, other = np.flatnonzero(mask), np.flatnonzero(~mask)
    want = int(k * share)
    if len(tracked) == 0 or len(other) == 0:
        return sample_indices(len(mask), k, rng)
    if replace_tracked:
        t = rng.choice(tracked, want, replace=True)
    else:
        t = rng.choice(tracked, min(want, len(tracked)), replace=False)
    rest = k - len(t)
    o = rng.choice(other, rest, replace=rest > len(other))
    return rng.permutation(np.concatenate([t, o]))


def ray_consistent_indices(ray1: np.ndarray, ray2: np.ndarray, k: int, rng: np.random.Generator
                           ) -> tuple[np.ndarray, np.ndarray]:
    """``k`` indices into each cloud that keep the same rays in both: the rays of either frame are
    ranked once at random, and each cloud keeps its ``k`` points of the lowest-ranked rays
    (clouds of at most ``k`` points are taken whole and padded as :func:`sample_indices` does).

    Each cloud alone is still a uniform random sample, but a static surface point of pc1 keeps
    its pc2 twin (the same ray's return) wherever both frames have it, as in a sensor with fewer
    beams. Drawn independently, a 2,048-of-4,096 sample leaves half of the static points without
    their twin, and Chamfer then rewards moving them onto the next return.
    """
    rays = np.union1d(ray1, ray2)  # sorted
    rank = rng.permutation(len(rays))  # of each ray, by its position in ``rays``

    def lowest(ray: np.ndarray) -> np.ndarray:
        if len(ray) <= k:
            return sample_indices(len(ray), k, rng)
        return rng.permutation(np.argpartition(rank[np.searchsorted(rays, ray)], k - 1)[:k])

    return lowest(ray1), lowest(ray2)


def pair_indices(pair: ScenePair, n_points: int, rng: np.random.Generator,
                 tracked_share: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The points of each cloud a sample takes, the one sampling rule of training, evaluation and
    ``dashboards.predict``: ``tracked_share`` > 0 (test pairs with tracked boxes) draws that share of
    each cloud from points inside tracked boxes; otherwise pairs with beam indices keep the same rays
    in both clouds (:func:`ray_consistent_indices`) and others are sampled uniformly, each cloud on its own."""
    if tracked_share > 0 and pair.tracked1 is not None and pair.tracked2 is not None:
        return (split_indices(pair.tracked1, n_points, tracked_share, rng, replace_tracked=False),
                split_indices(pair.tracked2, n_points, tracked_share, rng, replace_tracked=True))
    if pair.ray1 is not None and pair.ray2 is not None:
        return ray_consistent_indices(pair.ray1, pair.ray2, n_points, rng)
    return sample_indices(len(pair.pc1), n_points, rng), sample_indices(len(pair.pc2), n_points, rng)


def pair_centre(pair: ScenePair) -> np.ndarray:
    """pc1's centroid (computed in float64): every sample is centred on it."""
    return pair.pc1.mean(axis=0, dtype=np.float64).astype(np.float32)


def sample_pair(pair: ScenePair, n_points: int, rng: np.random.Generator,
                tracked_share: float = 0.0) -> dict[str, np.ndarray]:
    """``n_points`` per cloud (:func:`pair_indices`), centred on pc1's centroid, with the ground truth,
    tracked mask and static probability of the sampled pc1 points when the pair has them."""
    i1, i2 = pair_indices(pair, n_points, rng, tracked_share)
    centre = pair_centre(pair)
    out = {"pc1": pair.pc1[i1] - centre, "pc2": pair.pc2[i2] - centre}
    if pair.flow is not None:
        out["flow"] = pair.flow[i1]
    if pair.tracked1 is not None:
        out["tracked"] = pair.tracked1[i1]
    if pair.static_prob is not None:
        valid = pair.static_valid[i1] if pair.static_valid is not None else np.ones(n_points, bool)
        out["static_valid"] = valid
        out["static_prob"] = np.where(valid, pair.static_prob[i1], 1.0).astype(np.float32)
    return out


def collate(samples: list[dict[str, np.ndarray]]) -> Batch:
    def stack(key: str) -> torch.Tensor | None:
        if not all(key in s for s in samples):
            return None
        return torch.from_numpy(np.stack([s[key] for s in samples]))

    if any("static_prob" in s for s in samples):  # pooled data: pairs without a camera count as static-agnostic
        n = samples[0]["pc1"].shape[0]
        for s in samples:
            s.setdefault("static_prob", np.ones(n, np.float32))
            s.setdefault("static_valid", np.zeros(n, bool))
    return Batch(pc1=stack("pc1"), pc2=stack("pc2"), flow=stack("flow"), static_prob=stack("static_prob"),
                 static_valid=stack("static_valid"), tracked=stack("tracked"))


def iterate_batches(
    pairs: Sequence[ScenePair], batch_size: int, n_points: int, rng: np.random.Generator, shuffle: bool = True
) -> Iterator[Batch]:
    """One pass over ``pairs`` (an epoch), sampling ``n_points`` per cloud."""
    order = rng.permutation(len(pairs)) if shuffle else np.arange(len(pairs))
    for start in range(0, len(order), batch_size):
        chunk = order[start: start + batch_size]
        yield collate([sample_pair(pairs[i], n_points, rng) for i in chunk])
