"""Algorithms on quadratic client objectives with known answers, through the real client
phases, local loop and round loop (fedrsu.fl.quadratic)."""
import numpy as np
import pytest
import torch

from fedrsu.fl.algorithms import build_algorithm
from fedrsu.fl.algorithms.pfedgraph import graph_weights, project_to_simplex
from fedrsu.config import TrainConfig
from fedrsu.fl.quadratic import QuadraticFederation, QuadraticTask, global_optimum

SGD = TrainConfig(optimizer="sgd", lr=0.05, batch_size=1, local_epochs=1.0)


def heterogeneous():
    """Different curvatures, optima and local step counts: FedAvg drifts."""
    return {
        "a": QuadraticTask(np.array([1.0, 4.0]), np.array([0.0, 2.0]), num_samples=1, steps_per_epoch=2),
        "b": QuadraticTask(np.array([4.0, 1.0]), np.array([4.0, -2.0]), num_samples=1, steps_per_epoch=20),
    }


def fedavg_fixed_point(tasks, lr):
    """x with sum_i p_i (1 - (1 - lr a_i)^K_i)(b_i - x) = 0: FedAvg's limit with K_i local GD steps."""
    w = {c: (1 - (1 - lr * t.curvature) ** t.steps_per_epoch) * t.num_samples for c, t in tasks.items()}
    return sum(w[c] * t.optimum for c, t in tasks.items()) / sum(w.values())


def run(name, tasks, rounds, hparams=None, train=SGD, **kw):
    fed = QuadraticFederation(tasks, build_algorithm(name, hparams or {}), train, **kw)
    fed.run(rounds)
    return fed


def test_fedavg_converges_to_its_fixed_point_not_the_optimum():
    tasks = heterogeneous()
    tasks["b"].num_samples = 3
    fed = run("fedavg", tasks, 300)
    np.testing.assert_allclose(fed.x, fedavg_fixed_point(tasks, SGD.lr), atol=1e-4)
    assert np.linalg.norm(fed.x - global_optimum(tasks)) > 0.5


def test_scaffold_reaches_the_global_optimum_where_fedavg_drifts():
    tasks = heterogeneous()
    opt = global_optimum(tasks)
    np.testing.assert_allclose(run("scaffold", tasks, 300).x, opt, atol=1e-4)
    assert np.linalg.norm(run("fedavg", tasks, 300).x - opt) > 1.0


def test_scaffold_control_variates_live_on_clients_and_server():
    fed = run("scaffold", heterogeneous(), 3)
    ci = {c: cl.state["scaffold_ci"]["body.w"] for c, cl in fed.clients.items()}
    np.testing.assert_allclose(fed.state.broadcast["scaffold_c"]["body.w"], (ci["a"] + ci["b"]) / 2, atol=1e-5)
    assert "body.seen" not in ci  # buffers are never corrected


def test_fednova_removes_the_objective_inconsistency_of_unequal_steps():
    # same curvature, optima 0 and 10, 1 vs 10 local steps: FedAvg leans to the busy client
    tasks = {"a": QuadraticTask(np.ones(1), np.zeros(1), 1, 1), "b": QuadraticTask(np.ones(1), np.full(1, 10.0), 1, 10)}
    train = TrainConfig(optimizer="sgd", lr=0.01, batch_size=1)
    avg, nova = run("fedavg", tasks, 400, train=train).x[0], run("fednova", tasks, 400, train=train).x[0]
    assert avg > 8.5  # ~ sum tau_i b_i / sum tau_i
    assert abs(nova - 5.0) < 0.2  # the optimum of (f_a + f_b) / 2


def test_fednova_solver_norm_for_momentum_matches_the_paper():
    from fedrsu.fl.algorithms.fednova import solver_norm

    rho, tau = 0.9, 5
    a = [sum(rho**j for j in range(t + 1)) for t in range(tau)]  # weights of each gradient in the final iterate
    assert solver_norm(tau, "sgd", rho) == pytest.approx(sum(a))
    assert solver_norm(tau, "adam", 0.0) == tau


def test_feddyn_reaches_the_global_optimum():
    tasks = heterogeneous()
    np.testing.assert_allclose(run("feddyn", tasks, 400, {"alpha": 0.5}).x, global_optimum(tasks, {"a": 1, "b": 1}), atol=1e-3)


def test_fedprox_one_round_matches_proximal_gradient_descent():
    # local GD on f_i + mu/2 ||x - x0||^2 from x0 = 0: x_K = x~ (1 - (1 - lr (a + mu))^K), x~ = a b / (a + mu)
    tasks, mu = heterogeneous(), 10.0
    expect = {c: t.curvature * t.optimum / (t.curvature + mu) * (1 - (1 - SGD.lr * (t.curvature + mu)) ** t.steps_per_epoch)
              for c, t in tasks.items()}
    np.testing.assert_allclose(run("fedprox", tasks, 1, {"mu": mu}).x, (expect["a"] + expect["b"]) / 2, atol=1e-5)


def test_fedavgm_momentum_accumulates_the_pseudo_gradient():
    tasks = {"a": QuadraticTask(np.ones(1), np.full(1, 4.0), 1, 1)}
    train = TrainConfig(optimizer="sgd", lr=0.5, batch_size=1)
    fed = run("fedavgm", tasks, 2, {"momentum": 0.5}, train=train)
    # round 0: g = 0 - 2 = -2, v = -2, x = 2; round 1: local -> 3, g = -1, v = 0.5 * -2 - 1 = -2, x = 4
    np.testing.assert_allclose(fed.x, [4.0], atol=1e-6)


def test_buffers_are_averaged_not_optimized():
    tasks = heterogeneous()
    fed = run("fedadam", tasks, 1)
    # 'seen' counts mini-batches: 2 and 20 -> the uniform-weight mean 11, untouched by Adam
    assert float(fed.state.params["body.seen"]) == pytest.approx(11.0)


def test_ditto_personal_model_solves_its_regularised_objective():
    tasks = heterogeneous()
    free = run("ditto", tasks, 30, {"lam": 0.0})
    np.testing.assert_allclose(free.personal_x("a"), tasks["a"].optimum, atol=1e-3)  # lambda = 0: Local
    lam = 5.0
    tied = run("ditto", tasks, 80, {"lam": lam})
    a = tasks["a"]  # argmin_v f_a(v) + lam/2 ||v - w||^2, w the (converged) global model
    np.testing.assert_allclose(tied.personal_x("a"), (a.curvature * a.optimum + lam * tied.x) / (a.curvature + lam), atol=1e-3)


@pytest.mark.parametrize("name", ["fedper", "fedrep"])
def test_personal_heads_never_leave_their_clients(name):
    # the last coordinate is the head; clients disagree on it
    tasks = {"a": QuadraticTask(np.ones(2), np.array([1.0, -3.0]), 1, 5), "b": QuadraticTask(np.ones(2), np.array([1.0, 3.0]), 1, 5)}
    fed = QuadraticFederation(tasks, build_algorithm(name), SGD, head_dim=1)
    sent = []
    real_fit = fed.executor.fit

    def spy(*args):
        out = real_fit(*args)
        sent.extend(u.params for u in out.values())
        return out

    fed.executor.fit = spy
    fed.run(40)
    assert sent and all("head.w" not in p for p in sent)
    assert float(fed.state.params["head.w"][0]) == 0.0  # the server's head never moves
    assert fed.personal_x("a")[1] == pytest.approx(-3.0, abs=1e-3)
    assert fed.personal_x("b")[1] == pytest.approx(3.0, abs=1e-3)
    assert fed.x[0] == pytest.approx(1.0, abs=1e-3)  # the shared body still converges


def test_pfedme_personal_models_sit_between_local_and_global():
    tasks = heterogeneous()
    fed = run("pfedme", tasks, 50, {"lam": 1.0, "eta": 0.5, "beta": 1.0, "inner_steps": 5})
    for c in tasks:
        theta = fed.personal_x(c)
        assert np.linalg.norm(theta - tasks[c].optimum) < np.linalg.norm(fed.x - tasks[c].optimum)


def test_simplex_projection_is_exact():
    rng = np.random.default_rng(0)
    for _ in range(50):
        v = rng.normal(size=6) * 3
        x = project_to_simplex(v)
        assert x.min() >= 0 and x.sum() == pytest.approx(1.0)
        # KKT: x_j = max(v_j - t, 0) for one threshold t, and no feasible point is closer
        t = (v - x)[x > 0]
        np.testing.assert_allclose(t, t[0], atol=1e-12)
        for _ in range(20):
            y = rng.dirichlet(np.ones(6))
            assert np.sum((x - v) ** 2) <= np.sum((y - v) ** 2) + 1e-12


def test_pfedgraph_graph_equal_for_identical_clients_and_split_for_two_groups():
    same = graph_weights(np.tile([1.0, 2.0, 3.0], (4, 1)), np.full(4, 0.25), lam=0.1)
    np.testing.assert_allclose(same, 0.25, atol=1e-12)
    deltas = np.array([[1.0, 0.1], [1.0, -0.1], [-1.0, 0.1], [-1.0, -0.1]])
    split = graph_weights(deltas, np.full(4, 0.25), lam=0.1)
    np.testing.assert_allclose(split[:2, 2:], 0.0, atol=1e-12)
    np.testing.assert_allclose(split[2:, :2], 0.0, atol=1e-12)
    np.testing.assert_allclose(split.sum(axis=1), 1.0)


def test_pfedgraph_separates_two_groups_of_clients():
    g1, g2 = np.array([2.0, 2.0]), np.array([-2.0, -2.0])
    tasks = {f"{g}{i}": QuadraticTask(np.ones(2), opt + 0.1 * i, 1, 3) for g, opt in (("p", g1), ("n", g2)) for i in range(2)}
    fed = run("pfedgraph", tasks, 15, {"lam": 0.1, "alpha": 0.0})
    graph = fed.state.hook_state["pfedgraph"]["graph"]
    assert graph["p0"]["n0"] + graph["p0"]["n1"] < 1e-9 and graph["n1"]["p0"] + graph["n1"]["p1"] < 1e-9
    assert graph["p0"]["p1"] > 0.2
    assert np.all(fed.personal_x("p0") > 1.5) and np.all(fed.personal_x("n0") < -1.5)


def test_quadratic_federation_is_deterministic():
    a, b = run("scaffold", heterogeneous(), 5), run("scaffold", heterogeneous(), 5)
    assert np.array_equal(a.x, b.x)
    torch.manual_seed(1)  # unrelated global RNG use does not change results
    assert np.array_equal(run("scaffold", heterogeneous(), 5).x, a.x)
