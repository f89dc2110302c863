"""Every neighbour op against an independent brute-force implementation (values and gradients)."""
import numpy as np
import pytest
import torch

from fedrsu.sceneflow import fps, ops
from single_thread import one_torch_thread  # noqa: F401  (autouse fixture)


@pytest.fixture(autouse=True)
def open3d_cpu_search():
    """The CPU searches of these tests are open3d's at every size (``auto`` would answer the small clouds
    densely): they check open3d's path against the brute-force and dense ones. tests/test_ops_auto_search.py
    checks ``auto``."""
    previous = ops.set_cpu_search("open3d")
    yield
    ops.set_cpu_search(previous)


def _clouds(seed: int, b: int, m: int, n: int, scale: float = 3.0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, m, 3, generator=g) * scale, torch.randn(b, n, 3, generator=g) * scale


def _sq_dist(q: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    return ((q.unsqueeze(2) - r.unsqueeze(1)) ** 2).sum(-1)


def _ball_query_loops(q: np.ndarray, r: np.ndarray, radius: float, k: int) -> np.ndarray:
    """The CUDA kernel's loop, literally: first k in index order with d^2 < r^2, pad with the first, else 0."""
    out = np.zeros((len(q), k), dtype=np.int64)
    r2 = np.float32(radius) * np.float32(radius)
    for i, p in enumerate(q):
        hits = [j for j in range(len(r)) if ((p - r[j]) ** 2).sum(dtype=np.float32) < r2][:k]
        if hits:
            out[i] = hits + [hits[0]] * (k - len(hits))
    return out


def _fps_loops(x: np.ndarray, m: int) -> list[int]:
    chosen, dist = [0], np.full(len(x), np.inf)
    for _ in range(m - 1):
        dist = np.minimum(dist, ((x - x[chosen[-1]]) ** 2).sum(1))
        chosen.append(int(dist.argmax()))
    return chosen


@pytest.mark.parametrize("b,m,n,k", [(1, 50, 80, 1), (2, 300, 500, 16), (3, 64, 64, 64)])
def test_knn_equals_brute_force_nearest_first(b, m, n, k):
    q, r = _clouds(0, b, m, n)
    expected = _sq_dist(q, r).topk(k, dim=-1, largest=False).indices
    got = ops.knn(q, r, k)
    assert got.dtype == torch.long and got.shape == (b, m, k)
    assert torch.equal(got, expected)
    assert torch.equal(ops.knn_dense(q, r, k), expected)


def test_knn_rejects_bad_arguments():
    q, r = _clouds(1, 1, 4, 5)
    with pytest.raises(ValueError, match="k=6"):
        ops.knn(q, r, 6)
    with pytest.raises(ValueError, match="batch sizes differ"):
        ops.knn(q, torch.zeros(2, 5, 3), 1)
    with pytest.raises(ValueError, match=r"\(B, M, 3\)"):
        ops.knn(q[..., :2], r, 1)


def test_gathered_knn_distances_have_the_dense_gradient():
    q, r = _clouds(2, 2, 40, 60)
    q1, r1 = q.clone().requires_grad_(), r.clone().requires_grad_()
    idx = ops.knn(q1, r1, 5)
    d = ((ops.gather(r1, idx) - q1.unsqueeze(2)) ** 2).sum(-1)
    (d * torch.linspace(0.5, 2, 5)).sum().backward()
    q2, r2 = q.clone().requires_grad_(), r.clone().requires_grad_()
    dense = _sq_dist(q2, r2).topk(5, dim=-1, largest=False).values
    (dense * torch.linspace(0.5, 2, 5)).sum().backward()
    assert torch.allclose(d, dense, atol=1e-5)
    assert torch.allclose(q1.grad, q2.grad, atol=1e-4) and torch.allclose(r1.grad, r2.grad, atol=1e-4)


@pytest.mark.parametrize("radius,k", [(0.8, 16), (1.5, 64), (4.0, 8), (0.05, 4)])
def test_ball_query_equals_the_cuda_loop(radius, k):
    q, r = _clouds(3, 2, 120, 200, scale=2.0)
    got = ops.ball_query(q, r, radius, k)
    for b in range(2):
        assert np.array_equal(got[b].numpy(), _ball_query_loops(q[b].numpy(), r[b].numpy(), radius, k))
    assert torch.equal(ops.ball_query_dense(q, r, radius, k), got)


def test_ball_query_pads_with_the_first_hit_and_uses_zero_without_hits():
    ref = torch.tensor([[[5.0, 0, 0], [0.1, 0, 0], [9.0, 0, 0], [0.2, 0, 0]]])
    query = torch.tensor([[[0.0, 0, 0], [50.0, 0, 0]]])
    idx = ops.ball_query(query, ref, 0.5, 4)
    assert idx.tolist() == [[[1, 3, 1, 1], [0, 0, 0, 0]]]


def test_farthest_point_order_equals_the_loop_and_nests():
    x, _ = _clouds(4, 2, 400, 1)
    order = fps.farthest_point_order(x, 100)
    for b in range(2):
        assert order[b].tolist() == _fps_loops(x[b].numpy().astype(np.float64), 100)
    assert torch.equal(fps.farthest_point_order(x, 30), order[:, :30])
    assert torch.equal(fps.farthest_point_order_torch(x, 100), order)
    # FPS of an FPS-ordered set returns its prefix: the nested levels of the published networks
    sub = ops.gather(x, order)
    assert torch.equal(fps.farthest_point_order(sub, 40), torch.arange(40).expand(2, 40))


def test_random_order_is_a_permutation_prefix_and_reproducible_outside_training():
    x, _ = _clouds(5, 3, 50, 1)
    a = ops.sample_order(x, 20, "random", training=False)
    assert torch.equal(a, ops.sample_order(x, 20, "random", training=False))
    assert all(len(set(row.tolist())) == 20 for row in a)
    torch.manual_seed(0)
    t1 = ops.sample_order(x, 20, "random", training=True)
    torch.manual_seed(0)
    assert torch.equal(t1, ops.sample_order(x, 20, "random", training=True))
    with pytest.raises(ValueError, match="unknown sampling method"):
        ops.sample_order(x, 20, "grid")


def test_gather_and_group_match_indexing_and_pass_gradients():
    xyz, _ = _clouds(6, 2, 30, 1)
    feat = torch.randn(2, 30, 5, requires_grad=True)
    idx = torch.randint(0, 30, (2, 7, 4))
    centres = xyz[:, :7]
    g = ops.group(xyz, centres, idx, feat)
    for b in range(2):
        expected = torch.cat([xyz[b][idx[b]] - centres[b].unsqueeze(1), feat[b][idx[b]]], -1)
        assert torch.allclose(g[b], expected)
    g[..., 3:].sum().backward()
    counts = torch.stack([torch.bincount(idx[b].flatten(), minlength=30) for b in range(2)]).float()
    assert torch.allclose(feat.grad, counts.unsqueeze(-1).expand(-1, -1, 5))


def test_nearest_distance_matches_the_dense_minimum_with_gradient():
    a, b = _clouds(7, 2, 100, 150)
    a1, b1 = a.clone().requires_grad_(), b.clone().requires_grad_()
    d = ops.nearest_distance(a1, b1)
    d.sum().backward()
    a2, b2 = a.clone().requires_grad_(), b.clone().requires_grad_()
    dense = _sq_dist(a2, b2).min(-1).values
    dense.sum().backward()
    assert torch.allclose(d, dense, atol=1e-5)
    assert torch.allclose(a1.grad, a2.grad, atol=1e-4) and torch.allclose(b1.grad, b2.grad, atol=1e-4)
    assert torch.allclose(ops.nearest_distance(a, b, squared=False), dense.detach().sqrt(), atol=1e-5)


def test_three_nn_interpolation_matches_brute_force_and_is_exact_at_source_points():
    dst, src = _clouds(8, 2, 90, 40)
    feat = torch.randn(2, 40, 6, requires_grad=True)
    out = ops.three_nn_interpolate(dst, src, feat)
    d2 = _sq_dist(dst, src)
    nn3 = d2.topk(3, dim=-1, largest=False)
    w = 1.0 / nn3.values.sqrt().clamp_min(1e-10)
    w = w / w.sum(-1, keepdim=True)
    expected = torch.stack([(feat[b][nn3.indices[b]] * w[b].unsqueeze(-1)).sum(1) for b in range(2)])
    assert torch.allclose(out, expected, atol=1e-5)
    g_out, = torch.autograd.grad(out.sum(), feat)
    g_exp, = torch.autograd.grad(expected.sum(), feat)
    assert torch.allclose(g_out, g_exp, atol=1e-5)
    at_src = ops.three_nn_interpolate(src, src, feat)
    assert torch.allclose(at_src, feat, atol=1e-5)


def test_centring_keeps_float32_search_exact_at_lidar_coordinates():
    q, r = _clouds(9, 1, 400, 400, scale=0.5)
    offset = torch.tensor([4.0e4, -2.5e4, 30.0])
    far1, far2 = (q.double() + offset).float(), (r.double() + offset).float()
    c1, c2, centre = ops.centre_clouds(far1, far2)
    assert torch.allclose(centre.double().squeeze(), (far1.double().mean(1)).squeeze())
    assert torch.allclose(c1 + centre, far1, atol=1e-2)
    idx = ops.knn(c1, c2, 8)
    expected = _sq_dist(c1.double(), c2.double()).topk(8, dim=-1, largest=False).indices
    assert (idx == expected).float().mean() > 0.999


# ---------------------------------------------------------------- the GPU paths on CPU tensors


def _tied_clouds(seed: int, b: int, n: int) -> torch.Tensor:
    """Clouds full of exact ties: half duplicates of the other half, one on an integer grid."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, n, 3, generator=g) * 4
    x[:, n // 2:] = x[:, : n - n // 2]
    x[0] = x[0].round()
    return x


def test_dense_ball_query_equals_the_cpu_path_with_ties_and_duplicates():
    q, r = _tied_clouds(10, 2, 150), _tied_clouds(11, 2, 260)
    for radius, k in [(1.0, 8), (2.0, 32), (3.0, 300)]:  # k > N pads with the first hit
        got = ops.ball_query(q, r, radius, k)
        assert torch.equal(ops.ball_query_dense(q, r, radius, k), got)
        for b in range(2):
            assert np.array_equal(got[b].numpy(), _ball_query_loops(q[b].numpy(), r[b].numpy(), radius, k))


def test_dense_knn_gives_the_cpu_paths_distances_with_ties_and_duplicates():
    q, r = _tied_clouds(12, 2, 120), _clouds(13, 2, 200, 1)[0] * 1.5
    r[:, 150:] = r[:, :50]  # a quarter of the reference points are duplicates
    r[0, :40] = q[0, :40]  # and some sit exactly on (integer-grid) queries
    k = 6
    cpu, dense = ops.knn(q, r, k), ops.knn_dense(q, r, k)
    d_cpu = ((ops.gather(r, cpu) - q.unsqueeze(2)) ** 2).sum(-1)
    d_dense = ((ops.gather(r, dense) - q.unsqueeze(2)) ** 2).sum(-1)
    assert torch.equal(d_cpu, d_dense)  # the same neighbour distances, ties or not
    full = _sq_dist(q, r).sort(dim=-1).values
    untied = (full[..., 1:k + 1] > full[..., :k]).all(-1)  # rows whose first k + 1 distances are distinct
    assert untied.any() and torch.equal(cpu[untied], dense[untied])
    same_d = d_dense[..., 1:] == d_dense[..., :-1]  # among equal distances the dense path is in index order
    assert (dense[..., 1:] > dense[..., :-1])[same_d].all()
    assert torch.equal(ops.nearest_distance(q, r), _sq_dist(q, r).min(-1).values)


def test_dense_search_chunks_give_the_unchunked_result(monkeypatch):
    q, r = _clouds(14, 2, 300, 500)
    whole_knn, whole_bq = ops.knn_dense(q, r, 8), ops.ball_query_dense(q, r, 1.5, 16)
    monkeypatch.setattr(ops, "_DENSE_CHUNK_CPU", 2 * 500 * 7)  # 7 query rows per chunk
    assert len(ops._row_chunks(q, 500)) == 43
    assert torch.equal(ops.knn_dense(q, r, 8), whole_knn)
    assert torch.equal(ops.ball_query_dense(q, r, 1.5, 16), whole_bq)


def test_the_dense_cpu_search_is_a_switch_and_auto_stays_the_default(monkeypatch):
    q, r = _clouds(15, 2, 50, 100)  # 5,000 entries: above auto's dense kNN
    ops.set_cpu_search(None)
    monkeypatch.delenv("FEDRSU_CPU_SEARCH", raising=False)
    assert ops.cpu_search_backend() == "auto"
    monkeypatch.setenv("FEDRSU_CPU_SEARCH", "dense")
    assert ops.cpu_search_backend() == "dense"
    monkeypatch.setattr(ops, "load_open3d", lambda: pytest.fail("the dense search must not load open3d"))
    assert torch.equal(ops.knn(q, r, 4), ops.knn_dense(q, r, 4))
    assert torch.equal(ops.ball_query(q, r, 1.0, 8), ops.ball_query_dense(q, r, 1.0, 8))
    monkeypatch.delenv("FEDRSU_CPU_SEARCH")

    def missing():
        raise ImportError("No module named 'open3d'")

    monkeypatch.setattr(ops, "load_open3d", missing)
    with pytest.raises(ImportError, match="FEDRSU_CPU_SEARCH=dense"):  # without open3d: an error, not a slow fallback
        ops.knn(q, r, 4)
    monkeypatch.setattr(ops._STATE, "cpu_search", None)
    assert ops.set_cpu_search("dense") is None and torch.equal(ops.knn(q, r, 4), ops.knn_dense(q, r, 4))
    assert ops.set_cpu_search(None) == "dense" and ops.cpu_search_backend() == "auto"
    with pytest.raises(ValueError, match="CPU search"):
        ops.set_cpu_search("kdtree")


@pytest.mark.parametrize("n,m", [(700, 500), (33, 33), (1, 1), (257, 64)])
def test_torch_fps_loop_equals_numpy_with_ties_and_duplicates(n, m):
    x = _tied_clouds(16, 3, n)
    want = fps.farthest_point_order(x, m)
    assert torch.equal(fps.farthest_point_order_torch(x, m), want)
    assert torch.equal(fps._fps_loop(x, m), want)
    same = torch.zeros(2, n, 3)  # every distance equal: argmax ties go to index 0, as numpy's
    assert torch.equal(fps._fps_loop(same, m), fps.farthest_point_order(same, m))
    if n >= 2:
        assert fps.farthest_point_order(same, m)[:, 1:].eq(0).all()


def test_torch_argmax_takes_the_first_maximum():
    d = torch.tensor([[1.0, 3.0, 3.0, 0.0, 3.0], [0.0, 0.0, 0.0, 0.0, 0.0]])
    assert torch.argmax(d, 1).tolist() == [1, 0] == np.argmax(d.numpy(), 1).tolist()


def test_triton_fps_kernel_equals_numpy_in_the_interpreter():
    """The Triton kernel itself, run by Triton's CPU interpreter (skipped where triton is absent)."""
    pytest.importorskip("triton")
    import subprocess
    import sys

    code = (
        "import torch\n"
        "from fedrsu.sceneflow import fps\n"
        "k = fps._build_triton_kernel()\n"
        "g = torch.Generator().manual_seed(0)\n"
        "x = torch.randn(2, 150, 3, generator=g) * 4\n"
        "x[:, 75:] = x[:, :75]\n"
        "x[0] = x[0].round()\n"
        "want = fps.farthest_point_order(x, 120)\n"
        "assert torch.equal(fps._fps_triton(x, 120, kernel=k), want), 'one tile'\n"
        "fps._TRITON_MAX_BLOCK = 32\n"
        "assert torch.equal(fps._fps_triton(x, 120, kernel=k), want), 'tiled'\n"
        "print('ok')\n"
    )
    env = {**__import__("os").environ, "TRITON_INTERPRET": "1"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_fps_backend_selection_self_checks_falls_back_and_says_why(monkeypatch):
    monkeypatch.setattr(fps._STATE, "backend", None)
    monkeypatch.setattr(fps._STATE, "why", {})
    monkeypatch.delenv("FEDRSU_FPS", raising=False)

    def wrong(xyz, m):
        return torch.zeros(xyz.shape[0], m, dtype=torch.long)

    def broken(xyz, m):
        raise RuntimeError("no graphs here")

    monkeypatch.setitem(fps._FPS_IMPLS, "triton", wrong)
    monkeypatch.setitem(fps._FPS_IMPLS, "cuda-graph", broken)
    with pytest.warns(RuntimeWarning, match="uses torch-loop"):
        assert fps._select_fps_backend(torch.device("cpu")) == "torch-loop"
    why = fps.fps_fallback_reasons()
    assert "other indices than the CPU path" in why["triton"] and "no graphs here" in why["cuda-graph"]
    assert fps.fps_backend("cpu") == "numpy"
    # a backend that passes the self-check but fails on a later shape hands over to the next one
    monkeypatch.setattr(fps._STATE, "backend", "cuda-graph")
    x = _tied_clouds(17, 2, 90)
    with pytest.warns(RuntimeWarning, match="uses torch-loop"):
        assert torch.equal(fps._fps_cuda(x, 40, None), fps.farthest_point_order(x, 40))
    assert fps._STATE.backend == "torch-loop"
    monkeypatch.setenv("FEDRSU_FPS", "cuda-graph")
    assert fps._select_fps_backend(torch.device("cpu")) == "cuda-graph"  # forced: no self-check, no fallback
    monkeypatch.setenv("FEDRSU_FPS", "fast")
    with pytest.raises(ValueError, match="FEDRSU_FPS"):
        fps._select_fps_backend(torch.device("cpu"))
