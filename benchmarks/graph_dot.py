"""What a captured CUDA graph is made of, read from its DOT dump (``CUDAGraph.debug_dump``).

``torch.cuda.CUDAGraph.enable_debug_mode()`` before the capture keeps the graph's nodes, and ``debug_dump(path)``
writes them with ``cudaGraphDebugDotPrint``: one DOT node per graph node, its label naming the node's kind
(``KERNEL``, ``MEMCPY``, ``MEMSET``, ``EVENT_RECORD``, ``HOST``, ...) and its parameters, and one edge per
dependency. A graph of thousands of kernels is unreadable as a picture; what a launch-time question needs is
which nodes are not kernels (copy-engine memcpys and memsets, host nodes), what runs before and after each, and
whether the graph branches (nodes with more than one dependency or dependent: work captured from several streams).

Used by ``benchmarks/profile_call.py --dump-graph``; tested on hand-written DOT text (``tests/test_graph_dot.py``).
"""

from __future__ import annotations

import collections
import re
from typing import Any

# a node statement: "name" [attributes]; an edge: "a" -> "b". Labels hold no brackets or quotes of their own.
_NODE = re.compile(r'"?(\w+)"?\s*\[([^\]]*)\]')
_EDGE = re.compile(r'"?(\w+)"?\s*->\s*"?(\w+)"?')
# a whole edge statement with its attributes ("a" -> "b" [headlabel=0], as cudaGraphDebugDotPrint writes every edge):
# removed before nodes are read, or its target would be read as a node whose label is the edge's attributes
_EDGE_STATEMENT = re.compile(r'"?\w+"?\s*->\s*"?\w+"?\s*(?:\[[^\]]*\])?')
_LABEL = re.compile(r'label\s*=\s*"((?:[^"\\]|\\.)*)"', re.DOTALL)
# the node's kind is a word of its own in the label, ahead of its parameters (a kernel named "memsetKernel" is a
# KERNEL: word boundaries keep the name from matching, and the first kind word wins)
_KIND = re.compile(r"\b(MEMCPY|MEMSET|KERNEL|EVENT_RECORD|EVENT_WAIT|WAIT_EVENT|EVENT|HOST|EMPTY|MEM_ALLOC|MEM_FREE|"
                   r"CONDITIONAL|CHILD_GRAPH)\b")
_FUNCTION = re.compile(r"(_Z\w+|\w*[Kk]ernel\w*)")
# the function as torch 2.11 / CUDA 13's dump writes it: "| {ID | 5 (topoId: 5241) | triton_red_fused_0\<\<\<..."
_TOPO_FUNCTION = re.compile(r"\(topoId: \d+\) \| ([^\\|}<\s]+)")


def _kind(label: str) -> str:
    found = _KIND.search(label.upper())
    return found.group(1) if found else "OTHER"


def _short(label: str, kind: str, width: int = 90) -> str:
    """A node's kind and, for a kernel, its function's name; else its label's parameters on one line."""
    if kind == "KERNEL":
        found = _TOPO_FUNCTION.search(label) or _FUNCTION.search(label)
        return f"KERNEL {found.group(1)[:width] if found else label[:width]}"
    flat = " ".join(label.replace("\\n", " ").replace("|", " ").replace("{", " ").replace("}", " ").split())
    return flat[: width * 2]


def summarize_dot(text: str, neighbours: int = 1) -> dict[str, Any]:
    """Node kinds with counts, every node that is not a kernel with what precedes and follows it (``neighbours``
    hops each way, by the edges), and the branching: nodes with more than one dependency (joins) or dependent
    (forks)."""
    labels: dict[str, str] = {}
    order: list[str] = []
    for name, attributes in _NODE.findall(_EDGE_STATEMENT.sub("", text)):
        if name in ("node", "edge", "graph"):  # DOT default-attribute statements
            continue
        found = _LABEL.search(attributes)
        if name not in labels:
            order.append(name)
        labels[name] = found.group(1) if found else attributes
    successors: dict[str, list[str]] = collections.defaultdict(list)
    predecessors: dict[str, list[str]] = collections.defaultdict(list)
    for source, target in _EDGE.findall(text):
        successors[source].append(target)
        predecessors[target].append(source)
    kinds = {name: _kind(label) for name, label in labels.items()}

    def around(name: str, links: dict[str, list[str]]) -> list[str]:
        seen, frontier = [], [name]
        for _ in range(neighbours):
            frontier = [n for node in frontier for n in links.get(node, [])]
            seen.extend(_short(labels.get(n, n), kinds.get(n, "OTHER")) for n in frontier)
        return seen

    others = [{"node": name, "kind": kinds[name], "label": _short(labels[name], kinds[name]),
               "before": around(name, predecessors), "after": around(name, successors)}
              for name in order if kinds[name] != "KERNEL"]
    return {
        "nodes": len(labels),
        "edges": sum(len(v) for v in successors.values()),
        "kinds": dict(collections.Counter(kinds.values()).most_common()),
        "joins": sum(len(predecessors.get(name, [])) > 1 for name in labels),
        "forks": sum(len(successors.get(name, [])) > 1 for name in labels),
        "not_kernels": others,
    }
