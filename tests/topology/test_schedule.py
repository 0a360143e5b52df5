"""Edge colouring and activation schedules."""

import pytest

from topology import (
    colour_classes,
    complete,
    edge_colouring,
    from_edges,
    line,
    ring,
    rounds_of,
    schedule,
    star,
)

GRAPHS = [ring(2), ring(3), ring(6), ring(7), line(5), star(6), complete(5), complete(6)]


@pytest.mark.parametrize("g", GRAPHS)
def test_edge_colouring_is_proper_and_complete(g):
    colours = edge_colouring(g)
    assert set(colours) == set(g.edges)
    for e1 in g.edges:
        for e2 in g.edges:
            if e1 != e2 and set(e1) & set(e2):
                assert colours[e1] != colours[e2], (e1, e2)
    max_deg = max(sum(q in e for e in g.edges) for q in range(g.n_nodes))
    assert max(colours.values()) + 1 <= 2 * max_deg - 1


def test_even_ring_uses_two_colours():
    assert len(colour_classes(ring(6))) == 2
    assert len(colour_classes(ring(3))) == 3


def test_colouring_is_the_greedy_one_over_sorted_edges():
    """Every process derives the same schedule from the colouring, so it is pinned: worked by
    hand, each edge in sorted order takes the smallest colour free at both its ends."""
    assert edge_colouring(ring(4)) == {(0, 1): 0, (0, 3): 1, (1, 2): 1, (2, 3): 0}
    assert edge_colouring(complete(4)) == {
        (0, 1): 0, (0, 2): 1, (0, 3): 2, (1, 2): 2, (1, 3): 1, (2, 3): 0,
    }  # fmt: skip


def test_cyclic_walks_edges_in_order_and_wraps():
    g = ring(3)
    s = schedule(g, "cyclic", 7)
    assert s == [(e,) for e in (g.edges * 3)[:7]]


@pytest.mark.parametrize("g", GRAPHS)
def test_matching_rounds_are_disjoint_and_cover(g):
    s = schedule(g, "matching", 10)
    assert len(s) == 10
    classes = colour_classes(g)
    for k, rnd in enumerate(s):
        nodes = [q for e in rnd for q in e]
        assert len(nodes) == len(set(nodes)), rnd
        assert rnd == classes[k % len(classes)]
    covered = {e for rnd in s[: len(classes)] for e in rnd}
    assert covered == set(g.edges)


def test_random_deterministic_and_seed_dependent():
    g = complete(5)
    a = schedule(g, "random", 50, seed=3, iteration=2)
    assert a == schedule(g, "random", 50, seed=3, iteration=2)
    assert a != schedule(g, "random", 50, seed=4, iteration=2)
    assert a != schedule(g, "random", 50, seed=3, iteration=3)
    assert all(len(rnd) == 1 and rnd[0] in g.edges for rnd in a)


def test_random_uniform_covers_all_edges():
    g = ring(4)
    s = schedule(g, "random", 400, seed=0, iteration=0)
    counts = {e: sum(rnd == (e,) for rnd in s) for e in g.edges}
    assert all(60 < c < 140 for c in counts.values()), counts


def test_random_respects_psi():
    g = ring(3)
    s = schedule(g, "random", 100, seed=1, psi={(0, 1): 1.0})
    assert all(rnd == ((0, 1),) for rnd in s)
    s = schedule(g, "random", 100, seed=1, psi=[0.0, 0.0, 2.0])
    assert all(rnd == (g.edges[2],) for rnd in s)
    with pytest.raises(ValueError, match="not in the graph"):
        schedule(g, "random", 5, psi={(0, 5): 1.0})
    with pytest.raises(ValueError, match="entries"):
        schedule(g, "random", 5, psi=[1.0])
    with pytest.raises(ValueError, match="non-negative"):
        schedule(g, "random", 5, psi=[1.0, -1.0, 1.0])


def test_schedule_errors():
    with pytest.raises(ValueError, match="schedule must be one of"):
        schedule(ring(3), "roundrobin", 3)
    with pytest.raises(ValueError, match="non-negative int"):
        schedule(ring(3), "cyclic", -1)
    assert schedule(ring(3), "cyclic", 0) == []


def test_rounds_of_lists_own_rounds_in_order():
    g = from_edges(4, [(0, 1), (1, 2), (2, 3), (0, 3)])
    s = schedule(g, "matching", 4)
    for q in range(4):
        mine = rounds_of(s, q)
        assert [k for k, _ in mine] == sorted(k for k, _ in mine)
        assert all(q in e and e in s[k] for k, edges in mine for e in edges)
        # in a matching round q touches at most one edge
        assert all(len(edges) == 1 for _, edges in mine)
    # every active (round, edge) belongs to exactly its two endpoints
    total = sum(len(edges) for q in range(4) for _, edges in rounds_of(s, q))
    assert total == 2 * sum(len(r) for r in s)
    assert rounds_of(schedule(g, "cyclic", 4), 0) == [(0, ((0, 1),)), (1, ((0, 3),))]


@pytest.mark.parametrize("g", GRAPHS)
def test_jacobi_activates_every_link_in_every_round(g):
    s = schedule(g, "jacobi", 5)
    assert s == [g.edges] * 5
    for q in range(g.n_nodes):
        mine = rounds_of(s, q)
        assert [k for k, _ in mine] == list(range(5))  # no agent idles
        assert all(set(edges) == {e for e in g.edges if q in e} for _, edges in mine)


def test_rounds_of_groups_an_agents_links_and_skips_idle_rounds():
    g = ring(3)
    cyclic = schedule(g, "cyclic", 3)  # (0,1), (0,2), (1,2)
    assert rounds_of(cyclic, 0) == [(0, ((0, 1),)), (1, ((0, 2),))]
    assert rounds_of(cyclic, 2) == [(1, ((0, 2),)), (2, ((1, 2),))]
    assert rounds_of(schedule(g, "jacobi", 2), 1) == [(0, ((0, 1), (1, 2))), (1, ((0, 1), (1, 2)))]
