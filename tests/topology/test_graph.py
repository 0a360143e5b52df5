"""Graph builders, validation, incidence signs and neighbourhoods."""

import itertools

import pytest

from topology import (
    Graph,
    build,
    complete,
    from_edges,
    incidence_sign,
    incident_edges,
    line,
    neighbours,
    other_end,
    ring,
    star,
)


def test_ring_two_nodes_has_one_edge():
    assert ring(2).edges == ((0, 1),)


def test_ring_is_the_cycle():
    g = ring(5)
    assert g.n_nodes == 5
    assert g.edges == ((0, 1), (0, 4), (1, 2), (2, 3), (3, 4))
    assert all(len(neighbours(g, q)) == 2 for q in range(5))


def test_line_star_complete():
    assert line(4).edges == ((0, 1), (1, 2), (2, 3))
    assert star(4).edges == ((0, 1), (0, 2), (0, 3))
    assert star(4, center=2).edges == ((0, 2), (1, 2), (2, 3))
    assert complete(4).edges == tuple(itertools.combinations(range(4), 2))


def test_build_by_name():
    assert build("ring", 4) == ring(4)
    assert build("line", 3) == line(3)
    assert build("star", 3) == star(3)
    assert build("complete", 3) == complete(3)
    assert build("edges", 3, [(2, 1), [0, 1]]).edges == ((0, 1), (1, 2))


@pytest.mark.parametrize(
    "args, match",
    [
        (("ring", 1), ">= 2"),
        (("hexagon", 3), "unknown topology"),
        (("edges", 3), "needs an edge list"),
        (("ring", 3, [(0, 1)]), "only accepted"),
    ],
)
def test_build_errors(args, match):
    with pytest.raises(ValueError, match=match):
        build(*args)


@pytest.mark.parametrize(
    "edges, match",
    [
        ([(0, 0), (0, 1)], "self loop"),
        ([(0, 1), (1, 0), (1, 2)], "duplicate"),
        ([(0, 1), (0, 1), (1, 2)], "duplicate"),
        ([(0, 1)], "not connected"),
        ([(0, 1), (1, 5)], "outside"),
        ([(0, 1, 2)], "not a pair"),
        ([("a", 1)], "not a pair of ints"),
    ],
)
def test_from_edges_validation(edges, match):
    with pytest.raises(ValueError, match=match):
        from_edges(3, edges)


def test_graph_direct_construction_validates():
    with pytest.raises(ValueError, match="sorted"):
        Graph(3, ((1, 2), (0, 1)))
    with pytest.raises(ValueError, match="low, high"):
        Graph(2, ((1, 0),))


def test_graph_is_frozen_and_hashable():
    g = ring(3)
    with pytest.raises(AttributeError):
        g.n_nodes = 4  # type: ignore[misc]
    assert hash(g) == hash(ring(3))


@pytest.mark.parametrize("g", [ring(2), ring(6), line(5), star(5, 3), complete(5)])
def test_incidence_signs_sum_to_zero_per_edge(g):
    for e in g.edges:
        signs = [incidence_sign(e, q) for q in e]
        assert sorted(signs) == [-1, 1]
        assert sum(signs) == 0
        assert incidence_sign(e, min(e)) == 1


def test_incidence_sign_rejects_non_endpoint():
    with pytest.raises(ValueError, match="not an endpoint"):
        incidence_sign((0, 1), 2)


def test_neighbours_and_incident_edges():
    g = ring(4)
    assert neighbours(g, 0) == (1, 3)
    assert incident_edges(g, 0) == ((0, 1), (0, 3))
    assert incident_edges(g, 2) == ((1, 2), (2, 3))
    assert other_end((1, 2), 2) == 1
    s = star(4)
    assert neighbours(s, 0) == (1, 2, 3)
    assert neighbours(s, 3) == (0,)
    with pytest.raises(ValueError):
        neighbours(g, 4)
