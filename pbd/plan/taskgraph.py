"""Task level: the transition graph of contact states over all demonstrations, and the best
sequence of states from ``free`` to assembled (Chen & McCarragher's discrete-event view).

Nodes are formations, with how often and by which demonstrations they were visited; edges
are the transitions that were demonstrated. The best sequence minimises the sum of the
states' costs (the denoised path lengths on them); among equal costs, the more often
demonstrated states win.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterable
from itertools import islice

import networkx as nx

from pbd.errors import PbdError
from pbd.learn.datasets import Segment
from pbd.task.contacts import FREE

#: weight of the visit count in breaking ties between equally long sequences [m per visit]
TIE_BREAK = 1e-9


class NoSequenceError(PbdError):
    """No demonstrated sequence of states leads from the start to the goal."""

    def __init__(self, start: str, goal: str):
        self.start, self.goal = start, goal
        super().__init__(f"no demonstrated sequence of contact states leads from {start!r} to {goal!r}")


def transition_graph(segments: Iterable[Segment], refused: Collection[Segment] = ()) -> nx.DiGraph:
    """Directed graph of formations from the demonstrations' segments (in order per demo).

    Node attributes: ``visits`` (number of segments), ``demos`` (set of names), ``segments``
    (list of Segment). Edge attributes: ``count`` and ``examples`` ((demo, from-segment
    index, to-segment index) in that demo's list, ``refused`` ones included).
    ``refused``: segments whose label the data contradict: not visits, and no transition
    passes through them (what really happened there is not known).
    """
    g = nx.DiGraph()
    by_demo: dict[str, list[Segment]] = {}
    for s in segments:
        by_demo.setdefault(s.demo, []).append(s)
    for demo, segs in by_demo.items():
        segs.sort(key=lambda s: s.start)
        for i, s in enumerate(segs):
            if s in refused:
                continue
            if s.state not in g:
                g.add_node(s.state, visits=0, demos=set(), segments=[])
            node = g.nodes[s.state]
            node["visits"] += 1
            node["demos"].add(demo)
            node["segments"].append(s)
            if i > 0 and segs[i - 1] not in refused:
                a = segs[i - 1].state
                if g.has_edge(a, s.state):
                    g.edges[a, s.state]["count"] += 1
                    g.edges[a, s.state]["examples"].append((demo, i - 1, i))
                else:
                    g.add_edge(a, s.state, count=1, examples=[(demo, i - 1, i)])
    return g


def _weight(graph: nx.DiGraph, cost: Callable[[str], float]) -> Callable[[str, str, dict], float]:
    """Edge weight u -> v [m]: the cost of passing through v, never below zero (Dijkstra),
    plus the tie-break that favours the more often demonstrated."""
    most = max(graph.nodes[n]["visits"] for n in graph)

    def weight(u, v, _data):
        return max(cost(v), 0.0) + TIE_BREAK * (most + 1 - graph.nodes[v]["visits"])

    return weight


def candidate_sequences(graph: nx.DiGraph, goal: str, cost: Callable[[str], float], limit: int,
                        start: str = FREE) -> list[list[str]]:
    """Up to ``limit`` demonstrated sequences from start to goal without a repeated state, in
    order of total state cost [m] (:func:`best_sequence`'s first). Raises NoSequenceError if
    there is none."""
    if start not in graph or goal not in graph or not nx.has_path(graph, start, goal):
        raise NoSequenceError(start, goal)
    return list(islice(nx.shortest_simple_paths(graph, start, goal, weight=_weight(graph, cost)), limit))


def best_sequence(graph: nx.DiGraph, goal: str | Collection[str], cost: Callable[[str], float],
                  start: str = FREE) -> list[str]:
    """The sequence of states from start to a goal of least total state cost [m].

    goal: one formation, or several (the sequence ends in the cheapest to reach; equal costs
    go to the first in sorted order). cost(state): the cost of passing through a state (its
    denoised path length); the start state costs nothing (the robot begins there). Ties go to
    the more often demonstrated.
    """
    goals = sorted({goal} if isinstance(goal, str) else set(goal))
    wanted = " or ".join(goals) if goals else "<no goal>"
    reachable = [g for g in goals if g in graph]
    if start not in graph or not reachable:
        raise NoSequenceError(start, wanted)

    dist, paths = nx.single_source_dijkstra(graph, start, weight=_weight(graph, cost))
    found = [g for g in reachable if g in dist]
    if not found:
        raise NoSequenceError(start, wanted)
    return paths[min(found, key=lambda g: dist[g])]
