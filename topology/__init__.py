"""Communication graphs and ADMM activation schedules (pure, no I/O)."""

from topology.graph import (
    GRAPH_KINDS,
    Edge,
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
    run_graph,
    star,
)
from topology.schedule import (
    Schedule,
    colour_classes,
    edge_colouring,
    rounds_of,
    schedule,
)

__all__ = [
    "GRAPH_KINDS",
    "Edge",
    "Graph",
    "Schedule",
    "build",
    "run_graph",
    "colour_classes",
    "complete",
    "edge_colouring",
    "from_edges",
    "incidence_sign",
    "incident_edges",
    "line",
    "neighbours",
    "other_end",
    "ring",
    "rounds_of",
    "schedule",
    "star",
]
