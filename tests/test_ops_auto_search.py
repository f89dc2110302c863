"""The default CPU search ``auto`` (fedrsu.sceneflow.ops): the dense torch search for small searches, open3d's
KD-tree for large ones, chosen from the clouds' sizes alone; and the dense search's shortcuts."""
import pytest
import torch

from fedrsu.sceneflow import ops
from single_thread import one_torch_thread  # noqa: F401  (autouse fixture)


@pytest.fixture(autouse=True)
def auto_search(monkeypatch):
    monkeypatch.delenv("FEDRSU_CPU_SEARCH", raising=False)
    with ops.cpu_search(None):
        yield


def _clouds(seed: int, b: int, m: int, n: int, scale: float = 3.0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, m, 3, generator=g) * scale, torch.randn(b, n, 3, generator=g) * scale


def _forced(search: str, fn, *args):
    with ops.cpu_search(search):
        return fn(*args)


def test_small_searches_are_dense_and_never_load_open3d(monkeypatch):
    monkeypatch.setattr(ops, "load_open3d", lambda: pytest.fail("a small search must not load open3d"))
    q, r = _clouds(0, 2, 32, 128)  # 4,096 entries per cloud: both ops' dense limits
    assert ops.cpu_search_backend() == "auto"
    assert torch.equal(ops.knn(q, r, 8), ops.knn_dense(q, r, 8))
    q, r = _clouds(1, 2, 128, 512)  # 65,536 entries: still the dense ball query
    assert torch.equal(ops.ball_query(q, r, 1.0, 16), ops.ball_query_dense(q, r, 1.0, 16))


def test_large_searches_are_open3ds():
    q, r = _clouds(2, 2, 128, 512)  # above the dense kNN's limit
    assert not ops.dense_searches_cpu("knn", 128, 512)
    assert torch.equal(ops.knn(q, r, 9), _forced("open3d", ops.knn, q, r, 9))
    q, r = _clouds(3, 2, 300, 600)  # above the dense ball query's limit
    assert not ops.dense_searches_cpu("ball_query", 300, 600)
    assert torch.equal(ops.ball_query(q, r, 1.0, 16), _forced("open3d", ops.ball_query, q, r, 1.0, 16))


def test_the_limits_and_what_an_actor_loads_up_front():
    assert ops.dense_searches_cpu("knn", 64, ops.KNN_DENSE_MAX_ENTRIES // 64)
    assert not ops.dense_searches_cpu("knn", 64, ops.KNN_DENSE_MAX_ENTRIES // 64 + 1)
    assert ops.dense_searches_cpu("ball_query", 128, ops.BALL_DENSE_MAX_ENTRIES // 128)
    assert not ops.dense_searches_cpu("ball_query", 128, ops.BALL_DENSE_MAX_ENTRIES // 128 + 1)
    assert not ops.cpu_searches_need_open3d(64) and ops.cpu_searches_need_open3d(512)
    assert not _forced("dense", ops.cpu_searches_need_open3d, 8192)
    assert _forced("open3d", ops.cpu_searches_need_open3d, 2)


def _nearest_first_by_sorting(d: torch.Tensor, k: int) -> torch.Tensor:
    """The dense kNN's definition: the k smallest, nearest first, equal distances in index order."""
    vals, idx = d.topk(k, dim=-1, largest=False, sorted=True)
    idx, perm = idx.sort(-1)
    perm = vals.gather(-1, perm).sort(dim=-1, stable=True).indices
    return idx.gather(-1, perm)


@pytest.mark.parametrize("tied", [False, True])
def test_the_untied_shortcut_gives_the_sorted_answer(tied):
    q, r = _clouds(4, 2, 200, 300)
    if tied:
        r[:, 150:] = r[:, :150]  # every reference point twice: ties among the selected
        q = q.round()
    d = ops._dense_sq_dist(q, r)
    assert torch.equal(ops._nearest_first(d, 7), _nearest_first_by_sorting(d, 7))


def test_cpu_chunks_stay_cache_sized():
    q, _ = _clouds(5, 2, 512, 512)
    chunks = ops._row_chunks(q, 512)
    assert all((s.stop - s.start) * 2 * 512 <= ops._DENSE_CHUNK_CPU for s in chunks)
    assert sum(len(range(*s.indices(512))) for s in chunks) == 512


def test_cpu_search_sets_the_search_for_its_block_only_even_when_it_raises():
    assert ops.cpu_search_backend() == "auto"
    with ops.cpu_search("dense"):
        assert ops.cpu_search_backend() == "dense"
    assert ops.cpu_search_backend() == "auto"
    with pytest.raises(RuntimeError), ops.cpu_search("open3d"):
        assert ops.cpu_search_backend() == "open3d"
        raise RuntimeError("inside")
    assert ops.cpu_search_backend() == "auto"
    with pytest.raises(ValueError, match="CPU search must be one of"), ops.cpu_search("kdtree"):
        pass
