"""Communication graphs: builders, validation, incidence signs and neighbourhoods.

Pure code, no I/O. An edge is a tuple ``(i, j)`` with ``i < j``; a :class:`Graph` keeps its
edges sorted so that every process enumerates them in the same order.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from run_contract.config import RunConfig

Edge = tuple[int, int]

GRAPH_KINDS = ("ring", "line", "star", "complete", "edges")


@dataclass(frozen=True)
class Graph:
    """An undirected, connected, simple graph on nodes ``0..n_nodes-1``."""

    n_nodes: int
    edges: tuple[Edge, ...]

    def __post_init__(self) -> None:
        _validate(self.n_nodes, self.edges)

    @property
    def n_edges(self) -> int:
        """Number of edges."""
        return len(self.edges)


def _check_n(n: int, minimum: int) -> None:
    if isinstance(n, bool) or not isinstance(n, int):
        raise ValueError(f"number of nodes must be an int, got {n!r}")
    if n < minimum:
        raise ValueError(f"number of nodes must be >= {minimum}, got {n}")


def _validate(n: int, edges: tuple[Edge, ...]) -> None:
    """Raise ValueError unless ``edges`` is a sorted, simple edge set of a connected graph."""
    _check_n(n, 1)
    if not isinstance(edges, tuple):
        raise ValueError("edges must be a tuple of (i, j) tuples")
    for e in edges:
        if not (isinstance(e, tuple) and len(e) == 2 and all(type(x) is int for x in e)):
            raise ValueError(f"edge {e!r} is not a pair of ints")
        i, j = e
        if i == j:
            raise ValueError(f"self loop on node {i} is not allowed")
        if i > j:
            raise ValueError(f"edge {e!r} must be written (low, high)")
        if not (0 <= i < n and 0 <= j < n):
            raise ValueError(f"edge {e!r} has an endpoint outside 0..{n - 1}")
    if len(set(edges)) != len(edges):
        dup = sorted({e for e in edges if edges.count(e) > 1})
        raise ValueError(f"duplicate edges: {dup}")
    if list(edges) != sorted(edges):
        raise ValueError("edges must be sorted")
    unreached = _unreached(n, edges)
    if unreached:
        raise ValueError(f"graph is not connected: nodes {unreached} unreachable from node 0")


def _unreached(n: int, edges: Iterable[Edge]) -> list[int]:
    """Nodes not reachable from node 0."""
    adj: dict[int, list[int]] = {q: [] for q in range(n)}
    for i, j in edges:
        adj[i].append(j)
        adj[j].append(i)
    seen = {0}
    stack = [0]
    while stack:
        for nb in adj[stack.pop()]:
            if nb not in seen:
                seen.add(nb)
                stack.append(nb)
    return [q for q in range(n) if q not in seen]


def from_edges(n: int, edges: Iterable[Sequence[int]]) -> Graph:
    """Build a graph from an edge list; pairs may be in any order and orientation.

    Raises ValueError on self loops, duplicates (also ``(i, j)`` with ``(j, i)``), endpoints
    out of range, or a disconnected graph.
    """
    _check_n(n, 1)
    norm: list[Edge] = []
    for e in edges:
        pair = tuple(e)
        if len(pair) != 2:
            raise ValueError(f"edge {e!r} is not a pair")
        try:
            i, j = (int(x) for x in pair)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"edge {e!r} is not a pair of ints") from exc
        if i == j:
            raise ValueError(f"self loop on node {i} is not allowed")
        norm.append((min(i, j), max(i, j)))
    if len(set(norm)) != len(norm):
        dup = sorted({e for e in norm if norm.count(e) > 1})
        raise ValueError(f"duplicate edges: {dup}")
    return Graph(n, tuple(sorted(norm)))


def ring(n: int) -> Graph:
    """The cycle 0-1-...-(n-1)-0 (for n = 2 the single edge (0, 1)); n >= 2."""
    _check_n(n, 2)
    if n == 2:
        return Graph(2, ((0, 1),))
    return from_edges(n, [(q, (q + 1) % n) for q in range(n)])


def line(n: int) -> Graph:
    """The path 0-1-...-(n-1); n >= 2."""
    _check_n(n, 2)
    return from_edges(n, [(q, q + 1) for q in range(n - 1)])


def star(n: int, center: int = 0) -> Graph:
    """Every node joined to ``center``; n >= 2."""
    _check_n(n, 2)
    if not 0 <= center < n:
        raise ValueError(f"center {center} outside 0..{n - 1}")
    return from_edges(n, [(center, q) for q in range(n) if q != center])


def complete(n: int) -> Graph:
    """Every pair of nodes joined; n >= 2."""
    _check_n(n, 2)
    return from_edges(n, [(i, j) for i in range(n) for j in range(i + 1, n)])


def build(name: str, n: int, edges: Iterable[Sequence[int]] | None = None) -> Graph:
    """Build a graph by name: ``ring``, ``line``, ``star``, ``complete`` or ``edges``.

    ``edges`` is required for (and only allowed with) ``name == "edges"``.
    """
    if name == "edges":
        if edges is None:
            raise ValueError("topology 'edges' needs an edge list")
        return from_edges(n, edges)
    if edges is not None:
        raise ValueError(f"an edge list is only accepted with topology 'edges', not {name!r}")
    builders = {"ring": ring, "line": line, "star": star, "complete": complete}
    if name not in builders:
        raise ValueError(f"unknown topology {name!r}; choose one of {', '.join(GRAPH_KINDS)}")
    return builders[name](n)


def run_graph(cfg: RunConfig) -> Graph:
    """A run's communication graph, as every process of it (and its access policy) builds it:
    the named topology over its N agents, or its edge list."""
    return build(cfg.topology, cfg.agents, cfg.edges or None)


def incidence_sign(edge: Edge, q: int) -> int:
    """C_e^q: +1 if q is the lower-index endpoint of ``edge``, -1 if the higher one."""
    i, j = edge
    if q == i:
        return 1
    if q == j:
        return -1
    raise ValueError(f"node {q} is not an endpoint of edge {edge}")


def _check_node(graph: Graph, q: int) -> None:
    if not 0 <= q < graph.n_nodes:
        raise ValueError(f"node {q} outside 0..{graph.n_nodes - 1}")


def incident_edges(graph: Graph, q: int) -> tuple[Edge, ...]:
    """E(q): the edges touching node q, in the graph's (sorted) edge order."""
    _check_node(graph, q)
    return tuple(e for e in graph.edges if q in e)


def neighbours(graph: Graph, q: int) -> tuple[int, ...]:
    """The nodes joined to q, sorted."""
    return tuple(sorted(j if i == q else i for i, j in incident_edges(graph, q)))


def other_end(edge: Edge, q: int) -> int:
    """The endpoint of ``edge`` that is not q."""
    incidence_sign(edge, q)
    return edge[1] if edge[0] == q else edge[0]
