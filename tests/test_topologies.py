"""Properties of topologies/schedule.py: Metropolis weights, schedules, Assumption 1, topology files."""
from __future__ import annotations

import itertools
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dnpg.model.config import TopologyConfig
from dnpg.errors import UserError
from topologies.schedule import (Graph, Schedule, TopologyWarning, build_schedule, check_assumption, complete,
                                 from_file, matchings, metropolis, ring)

TOPO_DIR = Path(__file__).resolve().parent.parent / "topologies"
SHIPPED = sorted(TOPO_DIR.glob("*.toml"))
RING6 = {(1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (1, 6)}


@st.composite
def graphs(draw, max_n: int = 9) -> Graph:
    n = draw(st.integers(1, max_n))
    pairs = list(itertools.combinations(range(1, n + 1), 2))
    chosen = draw(st.lists(st.sampled_from(pairs), unique=True)) if pairs else []
    return Graph(n, frozenset(chosen))


def assert_doubly_stochastic(W: np.ndarray) -> None:
    assert W.dtype == np.float64
    assert np.array_equal(W, W.T), "not symmetric"
    assert (W >= 0).all(), "negative weight"
    assert np.abs(W.sum(axis=1) - 1).max() <= 1e-12, "rows do not sum to 1"
    assert np.abs(W.sum(axis=0) - 1).max() <= 1e-12, "columns do not sum to 1"


# ------------------------------------------------------------------ shipped files

def test_the_four_files_are_shipped() -> None:
    names = {p.name for p in SHIPPED}
    assert {"matchings-6.toml", "ring-6.toml", "complete-6.toml", "star-6.toml"} <= names


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_file_loads_and_satisfies_assumption_1(path: Path) -> None:
    s = from_file(path, 6)
    assert s.n == 6
    report = check_assumption(s, window=s.period)
    assert report.reason is None, report.reason
    assert report.doubly_stochastic and report.symmetric and report.connected_over_window
    assert report.alpha > 0


def test_shipped_files_match_the_builtin_schedules() -> None:
    assert from_file(TOPO_DIR / "matchings-6.toml", 6) == matchings(6)
    assert from_file(TOPO_DIR / "ring-6.toml", 6) == ring(6)
    assert from_file(TOPO_DIR / "complete-6.toml", 6) == complete(6)
    star = from_file(TOPO_DIR / "star-6.toml", 6)
    assert star.period == 1 and star.graphs[0].neighbours(1) == (2, 3, 4, 5, 6)
    W = star.weights_at(0)
    assert W[0, 0] == pytest.approx(1 / 6) and W[1, 1] == pytest.approx(5 / 6)
    # isolating the hub leaves every leaf alone
    assert "isolating agents 1" in check_assumption(star, 1, isolated={1}).reason


# ------------------------------------------------------------------ Metropolis weights

@settings(max_examples=200, deadline=None)
@given(graphs())
def test_metropolis_symmetric_doubly_stochastic_with_alpha_bound(g: Graph) -> None:
    W = metropolis(g)
    assert W.shape == (g.n, g.n)
    assert_doubly_stochastic(W)
    max_deg = max((g.degree(i) for i in range(1, g.n + 1)), default=0)
    assert W[W > 0].min() >= 1 / (1 + max_deg) - 1e-15
    # off-diagonal support is exactly the edge set
    support = {(i + 1, j + 1) for i, j in zip(*np.nonzero(W)) if i < j}
    assert support == set(g.edges)
    for i, j in g.edges:
        assert W[i - 1, j - 1] == 1.0 / (1 + max(g.degree(i), g.degree(j)))


def test_metropolis_is_a_fresh_copy_and_diagonal_is_summed_in_order() -> None:
    g = ring(5).graphs[0]
    W = metropolis(g)
    W[0, 0] = 99.0
    assert metropolis(g)[0, 0] != 99.0
    W = metropolis(g)
    for i in range(5):
        off = 0.0
        for j in range(5):
            if j != i:
                off += W[i, j]
        assert W[i, i] == 1.0 - off


@pytest.mark.parametrize("n", range(1, 10))
def test_builtin_schedules_satisfy_assumption_1_over_their_period(n: int) -> None:
    for s in (matchings(n), ring(n), complete(n)):
        for tau in range(s.period):
            assert_doubly_stochastic(s.weights_at(tau))
        assert check_assumption(s, window=s.period).reason is None


# ------------------------------------------------------------------ the default schedule

def test_matchings_6_alternates_the_two_perfect_matchings() -> None:
    s = matchings(6)
    a, b = {(1, 2), (3, 4), (5, 6)}, {(2, 3), (4, 5), (1, 6)}
    for tau in range(10):
        assert set(s.graph_at(tau).edges) == (a if tau % 2 == 0 else b)
    assert set(a) | set(b) == RING6
    for g in s.graphs:
        assert all(g.degree(i) == 1 for i in range(1, 7))  # perfect matching => disconnected
        assert check_assumption(Schedule(6, (g,)), 1).connected_over_window is False
    assert check_assumption(s, 2).reason is None
    one = check_assumption(s, 1)
    assert not one.connected_over_window and "D=1" in one.reason
    assert one.doubly_stochastic and one.symmetric and one.alpha == 0.5


@pytest.mark.parametrize("n", [3, 4, 5, 7, 8])
def test_matchings_union_is_the_ring(n: int) -> None:
    s = matchings(n)
    assert s.period == 2
    first, second = (set(g.edges) for g in s.graphs)
    assert not first & second
    assert first | second == set(ring(n).graphs[0].edges)
    assert all(g.degree(i) <= 1 for i in range(1, n + 1) for g in s.graphs[:1])


def test_small_n_schedules() -> None:
    assert matchings(1).graphs == (Graph(1, frozenset()),)
    assert matchings(1).weights_at(0).tolist() == [[1.0]]
    assert [set(g.edges) for g in matchings(2).graphs] == [{(1, 2)}, {(1, 2)}]
    assert set(ring(2).graphs[0].edges) == {(1, 2)} and ring(1).graphs[0].edges == frozenset()
    with pytest.raises(UserError):
        matchings(0)


# ------------------------------------------------------------------ missing edges

@settings(max_examples=200, deadline=None)
@given(graphs(), st.data())
def test_missing_edges_keep_doubly_stochastic_and_move_weight_to_diagonals(g: Graph, data) -> None:
    edges = sorted(g.edges)
    missing = set(data.draw(st.lists(st.sampled_from(edges), unique=True))) if edges else set()
    s = Schedule(g.n, (g,))
    W0 = s.weights_at(0)
    W = s.weights_at(0, missing=missing)
    assert_doubly_stochastic(W)
    for i, j in missing:
        assert W[i - 1, j - 1] == 0.0 and W[j - 1, i - 1] == 0.0
    for i in range(1, g.n + 1):
        lost = sum(W0[i - 1, j - 1] for j in range(1, g.n + 1) if (min(i, j), max(i, j)) in missing)
        assert W[i - 1, i - 1] == pytest.approx(W0[i - 1, i - 1] + lost, abs=1e-15)
    # entries not touching a missing edge are unchanged (not Metropolis on the reduced graph)
    for i, j in g.edges - missing:
        assert W[i - 1, j - 1] == W0[i - 1, j - 1]


def test_missing_edge_is_not_recomputed_metropolis() -> None:
    star = Schedule(6, (Graph(6, frozenset((1, j) for j in range(2, 7))),))  # hub 1, all weights 1/6
    W = star.weights_at(0, missing={(1, 2)})
    assert W[0, 0] == pytest.approx(2 / 6) and W[1, 1] == 1.0 and W[0, 1] == 0.0
    assert W[0, 2] == pytest.approx(1 / 6)  # the other leaves keep their weight ...
    reduced = metropolis(Graph(6, frozenset((1, j) for j in range(3, 7))))
    assert reduced[0, 2] == pytest.approx(1 / 5)  # ... which Metropolis on the reduced star would change
    assert not np.allclose(W, reduced)


# ------------------------------------------------------------------ isolation and mixing rows

def test_isolation_removes_every_edge_of_the_isolated_agents() -> None:
    for s in (matchings(6), ring(6), complete(6)):
        for tau in range(4):
            g = s.graph_at(tau, isolated={2, 5})
            assert all(2 not in e and 5 not in e for e in g.edges)
            assert set(g.edges) == {e for e in s.graph_at(tau).edges if 2 not in e and 5 not in e}
            assert s.mixing_row(2, tau, isolated={2, 5}) == [(2, 1.0)]
            assert s.mixing_row(5, tau, isolated=frozenset({2, 5})) == [(5, 1.0)]
            assert_doubly_stochastic(s.weights_at(tau, isolated={2, 5}))


def test_isolation_that_disconnects_is_reported() -> None:
    rep = check_assumption(matchings(6), 2, isolated={2, 5})
    assert not rep.connected_over_window
    assert "isolating agents 2, 5" in rep.reason
    # isolating one agent of the complete graph leaves the others connected
    assert check_assumption(complete(6), 1, isolated={3}).reason is None


@pytest.mark.parametrize("name", ["matchings-6", "ring-6", "complete-6", "matchings-5"])
def test_mixing_row_is_sorted_and_matches_the_weights_row(name: str) -> None:
    kind, n = name.split("-")
    s = {"matchings": matchings, "ring": ring, "complete": complete}[kind](int(n))
    for tau, isolated, missing in itertools.product(range(3), [set(), {4}], [set(), {(1, 2), (2, 3)}]):
        W = s.weights_at(tau, isolated, missing)
        for i in range(1, s.n + 1):
            row = s.mixing_row(i, tau, isolated, missing)
            js = [j for j, _ in row]
            assert js == sorted(js) and i in js
            assert set(js) <= set(s.graph_at(tau, isolated).neighbours(i)) | {i}
            assert row == [(j + 1, W[i - 1, j]) for j in range(s.n) if W[i - 1, j] > 0]
            assert all(isinstance(a, float) and a > 0 for _, a in row)
            assert sum(a for _, a in row) == pytest.approx(1.0, abs=1e-12)


# ------------------------------------------------------------------ build_schedule

def test_build_schedule_builtin_kinds() -> None:
    assert build_schedule(TopologyConfig(), 6) == matchings(6)
    assert build_schedule(TopologyConfig(kind="ring"), 4) == ring(4)
    assert build_schedule(TopologyConfig(kind="complete"), 3) == complete(3)
    s = build_schedule(TopologyConfig(kind="file", file="matchings-6.toml"), 6, base_dir=TOPO_DIR)
    assert s == matchings(6)


def test_build_schedule_does_not_apply_isolation() -> None:
    s = build_schedule(TopologyConfig(isolate=[2, 5]), 6)
    assert s == matchings(6)


def test_disconnected_schedule_strict_raises_and_lax_warns(tmp_path: Path) -> None:
    f = tmp_path / "pair.toml"
    f.write_text('kind = "explicit"\n[[graphs]]\nedges = [[1, 2]]\n')
    with pytest.raises(UserError) as ei:
        build_schedule(TopologyConfig(kind="file", file="pair.toml", strict=True), 6, base_dir=tmp_path)
    assert "\n" not in str(ei.value) and "not connected" in str(ei.value) and "pair.toml" in str(ei.value)
    with pytest.warns(TopologyWarning, match="not connected"):
        s = build_schedule(TopologyConfig(kind="file", file=str(f), strict=False), 6)
    assert set(s.graphs[0].edges) == {(1, 2)}


def test_window_too_short_for_the_default_schedule() -> None:
    with pytest.raises(UserError, match="D=1"):
        build_schedule(TopologyConfig(window=1), 6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        build_schedule(TopologyConfig(window=3), 6)  # D >= 2 passes, no warning


def test_file_with_a_builtin_kind_uses_the_scenario_n(tmp_path: Path) -> None:
    f = tmp_path / "r.toml"
    f.write_text('kind = "ring"\n')
    assert from_file(f, 8) == ring(8)


# ------------------------------------------------------------------ malformed files

BAD = {
    "unknown agent": ('[[graphs]]\nedges = [[1, 2]]\n[[graphs]]\nedges = [[6, 7]]\n',
                      "graphs[1].edges: agent 7 does not exist (agents are 1..6)"),
    "agent zero": ('[[graphs]]\nedges = [[0, 2]]\n', "agent 0 does not exist"),
    "self-loop": ('[[graphs]]\nedges = [[3, 3]]\n', "graphs[0].edges: self-loop"),
    "duplicate edge": ('[[graphs]]\nedges = [[1, 2], [2, 1]]\n', "graphs[0].edges: duplicate edge 1-2"),
    "no graphs": ('kind = "explicit"\n', "at least one [[graphs]]"),
    "empty graphs": ('graphs = []\n', "at least one [[graphs]]"),
    "bad toml": ('[[graphs]\nedges = [[1, 2]]\n', "not valid TOML"),
    "extra key": ('[[graphs]]\nedges = [[1, 2]]\nweights = [0.5]\n', "graphs[0].weights: unknown key"),
    "extra top key": ('n = 6\n[[graphs]]\nedges = [[1, 2]]\n', "n: unknown key"),
    "unknown kind": ('kind = "torus"\n', "kind: Input should be"),
    "graphs with builtin kind": ('kind = "ring"\n[[graphs]]\nedges = [[1, 2]]\n', "only allowed with kind"),
    "not a pair": ('[[graphs]]\nedges = [[1, 2, 3]]\n', "graphs[0].edges[0]"),
    "string agent": ('[[graphs]]\nedges = [["1", "2"]]\n', "graphs[0].edges[0][0]"),
    "missing edges": ('[[graphs]]\n', "graphs[0].edges: required key is missing"),
}


@pytest.mark.parametrize("name", BAD)
def test_malformed_file_is_a_one_line_user_error(tmp_path: Path, name: str) -> None:
    text, expected = BAD[name]
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(UserError) as ei:
        from_file(f, 6)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(f"{f}: ")
    assert expected in msg


def test_missing_file_is_a_user_error(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="cannot read topology file"):
        build_schedule(TopologyConfig(kind="file", file="nope.toml"), 6, base_dir=tmp_path)


def test_shipped_6_agent_file_with_fewer_agents_names_the_agent() -> None:
    with pytest.raises(UserError, match=r"agent 5 does not exist \(agents are 1..4\)"):
        from_file(TOPO_DIR / "ring-6.toml", 4)
