"""Optimization expert: the paper's figures, invariances, the fast path, bad input."""

import numpy as np
import pytest

from controllers.expert import SdpStep, mst_seed, optimize, relay_laplacian_jacobian
from controllers.paper_figures import FIGURES, case
from sim.radio import ChannelModel, adjacency, algebraic_connectivity, laplacian

CH = ChannelModel()


@pytest.mark.parametrize("name", sorted(FIGURES))
def test_expert_reaches_paper_lambda2(name):
    task, expert, _, _, _ = case(name)
    lam_paper = algebraic_connectivity(np.vstack([task, expert]), CH)
    res = optimize(task, channel=CH)
    assert len(res.relay_xy) == len(expert)
    assert res.lambda2 == pytest.approx(algebraic_connectivity(np.vstack([task, res.relay_xy]), CH))
    assert res.lambda2 >= 0.97 * lam_paper
    if name != "circle_c":
        # same local optimum; in circle (c) the paper's expert stayed near the MST seed (0.026)
        # while the growing trust region escapes to a far better one (~0.099)
        assert res.lambda2 <= 1.03 * lam_paper


def test_line_b_relay_positions():
    task, expert, *_ = case("line_b")
    res = optimize(task)
    np.testing.assert_allclose(np.sort(res.relay_xy[:, 0]), expert[:, 0], atol=0.1)
    np.testing.assert_allclose(res.relay_xy[:, 1], 0, atol=0.1)


def test_mst_seed_splits_long_edges():
    task = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 20.0]])
    seed = mst_seed(task, CH)
    assert len(seed) == 3  # 100 m edge -> 4 hops of 25 m; 20 m edge needs none
    np.testing.assert_allclose(np.sort(seed[:, 0]), [25, 50, 75])
    assert algebraic_connectivity(np.vstack([task, seed]), CH) > 0
    assert len(mst_seed(np.array([[0.0, 0.0], [20.0, 0.0]]), CH)) == 0


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    xy = rng.uniform(-15, 15, (6, 2))
    n_task = 3
    dl = relay_laplacian_jacobian(xy, n_task, CH)
    h = 1e-6
    for k, (a, c) in enumerate([(a, c) for a in range(n_task, 6) for c in range(2)]):
        e = np.zeros_like(xy)
        e[a, c] = h
        fd = (laplacian(adjacency(xy + e, CH)) - laplacian(adjacency(xy - e, CH))) / (2 * h)
        np.testing.assert_allclose(dl[k], fd, atol=1e-7)


def test_sdp_is_dpp_and_improves():
    task, *_ = case("line_b")
    seed = mst_seed(task, CH)
    step = SdpStep(4, 2)
    assert step.problem.is_dcp(dpp=True)
    xy = np.vstack([task, seed])
    d = step.solve(xy, 2, CH, 0.5)
    assert np.abs(d).max() <= 0.5 + 1e-6
    trial = xy.copy()
    trial[2:] += d
    assert algebraic_connectivity(trial, CH) > algebraic_connectivity(xy, CH)


def _random_team(rng, n):
    half = rng.uniform(np.sqrt(np.pi * n * 0.4) * 29 / 2, 60)
    return rng.uniform(-half, half, (n, 2))


def test_invariance_to_order_and_frame():
    rng = np.random.default_rng(4)
    task = _random_team(rng, 4)
    lam = optimize(task).lambda2
    th = 1.1
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    assert optimize(task[::-1]).lambda2 == pytest.approx(lam, rel=0.01)
    assert optimize(task + [200.0, -70.0]).lambda2 == pytest.approx(lam, rel=0.01)
    assert optimize(task @ rot.T).lambda2 == pytest.approx(lam, rel=0.01)


def test_power_identity_for_the_expert():
    rng = np.random.default_rng(5)
    task = _random_team(rng, 3)
    hi = ChannelModel(21.0)
    s = hi.distance_scale(CH)
    res_hi = optimize(task / s, channel=hi)
    res_lo = optimize(task, channel=CH)
    assert res_hi.lambda2 == pytest.approx(res_lo.lambda2, rel=0.01)


def test_fast_path_within_one_percent_of_sdp():
    """The fast path used for data generation lands on the SDP's λ2 on average (same seeds).

    Both are local methods; on a few teams they settle in different local optima, in either
    direction, so the check is on the mean and median ratio, not on every team.
    """
    rng = np.random.default_rng(6)
    ratios = []
    while len(ratios) < 16:
        task = _random_team(rng, int(rng.integers(2, 7)))
        if len(mst_seed(task, CH)) == 0:
            continue
        ratios.append(optimize(task, method="hybrid").lambda2 / optimize(task, method="sdp").lambda2)
    ratios = np.array(ratios)
    assert ratios.mean() >= 0.99, ratios
    assert np.median(ratios) >= 0.999, ratios


@pytest.mark.parametrize("name", ["line_b", "line_d", "circle_a", "circle_e", "circle_f"])
def test_fast_path_matches_sdp_on_paper_figures(name):
    task, *_ = case(name)
    assert optimize(task, method="hybrid").lambda2 == pytest.approx(optimize(task, method="sdp").lambda2, rel=0.01)


@pytest.mark.parametrize("task, relay, msg", [
    (np.array([[0.0, np.nan], [40.0, 0.0]]), None, "NaN"),
    (np.zeros((2, 3)), None, "shape"),
    (np.zeros((1, 2)), None, "at least 2"),
    (np.array([[0.0, 0.0], [60.0, 0.0]]), np.array([[10.0, 0.0]]), "disconnected"),
    (np.array([[0.0, 0.0], [60.0, 0.0]]), np.array([[10.0, np.inf]]), "NaN or inf"),
])
def test_bad_input(task, relay, msg):
    with pytest.raises(ValueError, match=msg):
        optimize(task, relay_xy=relay)


def test_bad_power_and_method():
    with pytest.raises(ValueError, match="outside the supported range"):
        optimize(np.zeros((2, 2)) + [[0, 0], [50, 0]], channel=ChannelModel(50.0))
    with pytest.raises(ValueError, match="unknown expert method"):
        optimize(np.array([[0.0, 0.0], [50.0, 0.0]]), method="newton")


def test_no_relays_needed():
    res = optimize(np.array([[0.0, 0.0], [10.0, 0.0]]))
    assert res.relay_xy.shape == (0, 2) and res.lambda2 > 0.5
