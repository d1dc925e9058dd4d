"""Radio model and λ2: closed forms, the paper's figures, invariances, gradients, bad input."""

import numpy as np
import pytest
from scipy.special import erf

from controllers.paper_figures import FIGURES, case
from sim.radio import (
    ChannelModel,
    adjacency,
    algebraic_connectivity,
    connected,
    fiedler,
    lambda2_gradient,
    power_to_connect,
    rate_gradient,
)

CH = ChannelModel()


def test_verified_constants():
    assert CH.transition_distance == pytest.approx(16.40, abs=0.01)
    assert CH.cutoff_distance == pytest.approx(29.80, abs=0.01)
    assert ChannelModel(21.0).cutoff_distance == pytest.approx(203.0, abs=0.1)


def test_rate_is_continuous_monotone_and_clipped():
    d = np.linspace(0.5, 40, 4000)
    r = CH.rate(d)
    assert np.all(np.diff(r) <= 1e-12)
    assert np.all(r[d >= CH.cutoff_distance] == 0)
    dt = CH.transition_distance
    assert CH.rate(dt - 1e-9) == pytest.approx(CH.rate(dt + 1e-9), abs=1e-6)
    assert CH.rate(dt) == pytest.approx(CH.cutoff_rate, rel=1e-9)
    # below d_t the rate is Eq. 1 itself: erf(sqrt(P_T K d^-n / N0))
    snr = 10 ** ((0 - 53 + 70) / 10)
    assert CH.rate(10.0) == pytest.approx(erf(np.sqrt(snr * 10.0 ** -2.52)), rel=1e-12)


def test_rate_slope_matches_finite_differences():
    d = np.array([3.0, 10.0, 16.0, 20.0, 29.0])
    h = 1e-6
    fd = (CH.rate(d + h) - CH.rate(d - h)) / (2 * h)
    np.testing.assert_allclose(CH.rate_slope(d), fd, rtol=1e-5)


def test_worked_example():
    xy = np.array([[-23.39, 0], [23.39, 0], [0, 0]])
    assert algebraic_connectivity(xy, CH) == pytest.approx(0.1110, abs=1e-4)


@pytest.mark.parametrize("name", sorted(FIGURES))
def test_printed_configurations_match_paper(name):
    task, expert, lam_expert, cnn, lam_cnn = case(name)
    assert algebraic_connectivity(np.vstack([task, expert]), CH) == pytest.approx(lam_expert, abs=0.002)
    # the CNN's relays are printed to 2 decimals and its circle (a) λ2 to 2 digits (0.13 vs 0.1336)
    assert algebraic_connectivity(np.vstack([task, cnn]), CH) == pytest.approx(lam_cnn, abs=0.005)


def test_invariance_to_order_translation_rotation():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-30, 30, (8, 2))
    lam = algebraic_connectivity(xy, CH)
    assert lam > 0
    th = 0.7
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    assert algebraic_connectivity(xy[rng.permutation(8)], CH) == pytest.approx(lam, rel=1e-10)
    assert algebraic_connectivity(xy + [123.0, -45.0], CH) == pytest.approx(lam, rel=1e-10)
    assert algebraic_connectivity(xy @ rot.T, CH) == pytest.approx(lam, rel=1e-10)


@pytest.mark.parametrize("power", [-10.0, 5.0, 21.0, 35.0])
def test_power_only_rescales_distance(power):
    rng = np.random.default_rng(1)
    ch = ChannelModel(power)
    xy = rng.uniform(-1, 1, (7, 2)) * ch.cutoff_distance
    scale = ch.distance_scale(CH)
    assert algebraic_connectivity(xy, ch) == pytest.approx(algebraic_connectivity(xy * scale, CH), rel=1e-9)


def test_lambda2_gradient_matches_finite_differences():
    rng = np.random.default_rng(2)
    xy = rng.uniform(-20, 20, (6, 2))
    lam, grad = lambda2_gradient(xy, CH)
    h = 1e-6
    fd = np.zeros_like(xy)
    for i in range(len(xy)):
        for c in range(2):
            e = np.zeros_like(xy)
            e[i, c] = h
            fd[i, c] = (algebraic_connectivity(xy + e, CH) - algebraic_connectivity(xy - e, CH)) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-8)
    assert np.allclose(grad.sum(axis=0), 0, atol=1e-10)  # translation invariance


def test_rate_gradient_matches_finite_differences():
    xy = np.array([[0.0, 0.0], [10.0, 5.0], [-3.0, 18.0]])
    g = rate_gradient(xy, CH)
    h = 1e-6
    e = np.array([h, 0.0])
    a_plus = adjacency(xy + np.array([e, [0, 0], [0, 0]]), CH)
    a_minus = adjacency(xy - np.array([e, [0, 0], [0, 0]]), CH)
    np.testing.assert_allclose(g[0, :, 0], ((a_plus - a_minus) / (2 * h))[0], rtol=1e-5, atol=1e-10)


def test_fiedler_vector_is_eigenvector():
    xy = np.array([[0, 0], [15, 0], [30, 2], [10, 12.0]])
    lam, v = fiedler(xy, CH)
    a = adjacency(xy, CH)
    lap = np.diag(a.sum(1)) - a
    np.testing.assert_allclose(lap @ v, lam * v, atol=1e-12)
    assert abs(v.sum()) < 1e-10


def test_connected_and_power_to_connect():
    pair = np.array([[0.0, 0.0], [35.0, 0.0]])
    assert not connected(pair, CH)
    p = power_to_connect(pair)
    assert connected(pair, ChannelModel(p)) and not connected(pair, ChannelModel(p - 0.2))
    assert round(p / 0.2, 6) == int(round(p / 0.2))
    assert power_to_connect(np.array([[0.0, 0.0], [10.0, 0.0]])) == 0.0


@pytest.mark.parametrize("bad, msg", [
    (np.array([[0.0, np.nan], [1.0, 1.0]]), "NaN"),
    (np.array([[0.0, np.inf], [1.0, 1.0]]), "NaN or inf"),
    (np.zeros((3, 3)), "shape"),
    (np.zeros((1, 2)), "at least 2"),
])
def test_bad_positions(bad, msg):
    with pytest.raises(ValueError, match=msg):
        algebraic_connectivity(bad, CH)


@pytest.mark.parametrize("power", [-31.0, 41.0, float("nan")])
def test_bad_power(power):
    with pytest.raises(ValueError, match="outside the supported range"):
        ChannelModel(power)


def test_rate_and_slope_in_one_pass_gives_the_rate():
    for power in (-10.0, 0.0, 21.0):
        ch = ChannelModel(power)
        d = np.concatenate([[0.0, 1e-6], np.linspace(0.1, 1.5 * ch.cutoff_distance, 500),
                            [ch.transition_distance, ch.cutoff_distance]])
        np.testing.assert_allclose(ch.rate_and_slope(d)[0], ch.rate(d), rtol=1e-12, atol=1e-15)


def test_mst_edges_match_scipy_and_keep_coincident_points() -> None:
    from scipy.sparse.csgraph import minimum_spanning_tree

    from sim.radio import mst_edges, mst_relays, pairwise_distances

    rng = np.random.default_rng(8)
    for n in (2, 3, 7, 30):
        xy = rng.uniform(0, 200, (n, 2))
        i, j, length = mst_edges(xy)
        assert len(i) == n - 1
        np.testing.assert_allclose(length, np.hypot(*(xy[i] - xy[j]).T))
        assert length.sum() == pytest.approx(minimum_spanning_tree(pairwise_distances(xy)[1]).toarray().sum())
    # SciPy reads a zero distance as "no edge"; here two coincident agents are one edge of length 0
    xy = np.array([[0.0, 0.0], [0.0, 0.0], [100.0, 0.0]])
    assert sorted(mst_edges(xy)[2].tolist()) == [0.0, 100.0]
    assert mst_relays(xy, 29.0) == 3


@pytest.mark.parametrize("compiled", [True, False])
def test_split_teams_are_not_connected_whatever_the_shortcut(compiled: bool, monkeypatch: pytest.MonkeyPatch):
    """connected() (compiled: one λ2 call; NumPy: split teams from the d < d_c links alone) gives
    the same answer as λ2 > 5e-4 on random teams, chains at the range's edge and one robot off by
    a hair."""
    from sim import jit
    from sim.radio import algebraic_connectivity, links_join

    if compiled and not jit.ENABLED:
        pytest.skip("numba is off")
    monkeypatch.setattr(jit, "ENABLED", compiled)

    ch, rng = ChannelModel(0.0), np.random.default_rng(5)
    teams = [rng.uniform(0, 30 * np.sqrt(n), (n, 2)) for n in range(2, 30) for _ in range(30)]
    dc = ch.cutoff_distance
    for n in (2, 5, 17):
        for gap in (dc - 1e-6, dc, dc + 1e-6, 0.99 * dc):
            teams.append(np.c_[np.arange(n) * gap, np.zeros(n)])
    for team in teams:
        assert connected(team, ch) == (algebraic_connectivity(team, ch) > 5e-4)
        if not links_join(team, dc):
            assert algebraic_connectivity(team, ch) < 1e-9
