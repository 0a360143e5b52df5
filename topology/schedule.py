"""Edge colouring and ADMM activation schedules.

A schedule is a list of K rounds; each round is a tuple of edges active together. Every process
derives the same schedule from (graph, kind, K, seed, iteration) with no coordinator.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from run_contract.options import ScheduleKind, option
from topology.graph import Edge, Graph

Schedule = list[tuple[Edge, ...]]


def edge_colouring(graph: Graph) -> dict[Edge, int]:
    """A proper edge colouring (greedy over the sorted edges; deterministic).

    Returns colour indices 0..C-1; adjacent edges get different colours. Greedy uses at most
    2*max_degree - 1 colours.
    """
    used: dict[int, set[int]] = {q: set() for q in range(graph.n_nodes)}
    colours: dict[Edge, int] = {}
    for i, j in graph.edges:
        c = 0
        while c in used[i] or c in used[j]:
            c += 1
        colours[(i, j)] = c
        used[i].add(c)
        used[j].add(c)
    return colours


def colour_classes(graph: Graph) -> list[tuple[Edge, ...]]:
    """The colour classes of :func:`edge_colouring`, by colour index; edges sorted within."""
    colours = edge_colouring(graph)
    n_colours = max(colours.values()) + 1 if colours else 0
    return [tuple(e for e in graph.edges if colours[e] == c) for c in range(n_colours)]


def _edge_probs(graph: Graph, psi: Mapping[Edge, float] | Sequence[float] | None) -> np.ndarray:
    """Activation probabilities psi_e in the graph's edge order (uniform by default)."""
    if psi is None:
        return np.full(graph.n_edges, 1.0 / graph.n_edges)
    if isinstance(psi, Mapping):
        unknown = set(psi) - set(graph.edges)
        if unknown:
            raise ValueError(f"psi names edges not in the graph: {sorted(unknown)}")
        p = np.array([float(psi.get(e, 0.0)) for e in graph.edges])
    else:
        p = np.asarray(psi, dtype=float)
        if p.shape != (graph.n_edges,):
            raise ValueError(f"psi must have {graph.n_edges} entries, got shape {p.shape}")
    if not np.all(np.isfinite(p)) or np.any(p < 0) or p.sum() <= 0:
        raise ValueError("psi must be finite, non-negative and not all zero")
    return p / p.sum()


def schedule(
    graph: Graph,
    kind: ScheduleKind | str,
    n_activations: int,
    seed: int = 0,
    iteration: int = 0,
    psi: Mapping[Edge, float] | Sequence[float] | None = None,
) -> Schedule:
    """The K = ``n_activations`` activation rounds of one policy iteration.

    - ``cyclic``: one edge per round, the graph's edges in order, wrapping;
    - ``random``: one edge per round drawn with probabilities ``psi`` (uniform by default)
      from ``numpy.random.default_rng([seed, iteration])``;
    - ``matching``: round k is colour class ``k mod C`` of :func:`edge_colouring`;
    - ``jacobi``: every round activates every link: each agent takes one primal step per
      round with all its links (the |E(q)|β of eq. 36 covers several), so none idles.

    ``seed`` and ``iteration`` are only used by ``random`` but are validated always.
    """
    if isinstance(n_activations, bool) or not isinstance(n_activations, int) or n_activations < 0:
        raise ValueError(f"n_activations must be a non-negative int, got {n_activations!r}")
    if seed < 0 or iteration < 0:
        raise ValueError(f"seed and iteration must be >= 0, got {seed}, {iteration}")
    if graph.n_edges == 0:
        raise ValueError("a graph without edges has no activations")
    kind = option(ScheduleKind, kind, "schedule")
    if kind is ScheduleKind.CYCLIC:
        return [(graph.edges[k % graph.n_edges],) for k in range(n_activations)]
    if kind is ScheduleKind.RANDOM:
        rng = np.random.default_rng([seed, iteration])
        idx = rng.choice(graph.n_edges, size=n_activations, p=_edge_probs(graph, psi))
        return [(graph.edges[int(i)],) for i in idx]
    if kind is ScheduleKind.MATCHING:
        classes = colour_classes(graph)
        return [classes[k % len(classes)] for k in range(n_activations)]
    return [graph.edges] * n_activations  # ScheduleKind.JACOBI


def rounds_of(sched: Sequence[tuple[Edge, ...]], q: int) -> list[tuple[int, tuple[Edge, ...]]]:
    """Agent q's rounds ``(k, its links active in round k)``, rounds without one left out."""
    mine = [(k, tuple(e for e in rnd if q in e)) for k, rnd in enumerate(sched)]
    return [(k, edges) for k, edges in mine if edges]
