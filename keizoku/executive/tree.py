"""The executive's tree: tick a py_trees root and keep each node's *real* last status.

py_trees reports a node's status as whatever it is after the whole tick: a parallel that ends
invalidates its running children, a sequence without memory invalidates the rest, so ``tip()``
and ``status`` after the tick hide what the node actually returned (py_trees #132, #331). The
:class:`TreeTicker` records each node's status at the instant it yields from its own tick (the
generator protocol hands every ticked node back, in order, right after it updated), keeps the
last one per node, and times *tasks* (nodes with ``is_task = True``: skill behaviours and the
recognise-and-approach composites) from the tick they started running to the tick they ended.

Transitions go to the standard ``logging`` module (``keizoku.executive.tree``; INFO for tasks,
DEBUG for the rest; py_trees #419 asks for this) and to any ``on_change`` listeners (the
recording). The per-node work is one dictionary lookup, so the executive's overhead over bare
py_trees stays small even on 1000-node trees (``keizoku bench executive``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import py_trees

from keizoku.executive.common import STATUS_MARK, Status

log = logging.getLogger("keizoku.executive.tree")


@dataclass(frozen=True)
class NodeStatus:
    """One row of a tree snapshot."""

    depth: int
    name: str
    kind: str
    status: Status  # its real last status (what it returned the last time it was ticked)
    current: Status  # its status now (may be INVALID where a parent stopped it)
    message: str


def walk(root: py_trees.behaviour.Behaviour, depth: int = 0) -> Iterator[tuple[int, py_trees.behaviour.Behaviour]]:
    """(depth, node) in depth-first pre-order."""
    yield depth, root
    for child in root.children:
        yield from walk(child, depth + 1)


def reason_of(node: py_trees.behaviour.Behaviour) -> str:
    """The failure reason a node gives (executive and skill behaviours set ``reason``)."""
    return getattr(node, "reason", "") or ""


class TreeTicker:
    """Ticks ``root`` once per call and records what every node really did.

    Args:
        root: the tree's root behaviour.
        clock: anything with ``now`` (sim time).
    """

    def __init__(self, root: py_trees.behaviour.Behaviour, clock):
        self.root = root
        self.clock = clock
        self.count = 0
        self.nodes = [n for _, n in walk(root)]
        self.last: dict[py_trees.behaviour.Behaviour, Status] = {n: Status.INVALID for n in self.nodes}
        self.ticked_at: dict[py_trees.behaviour.Behaviour, int] = {}
        self.tasks = [n for n in self.nodes if getattr(n, "is_task", False)]
        self._task_set = set(self.tasks)
        self.durations: dict[str, float] = {}
        self._open: dict[py_trees.behaviour.Behaviour, float] = {}
        self.on_change: list[Callable[[float, py_trees.behaviour.Behaviour, Status, Status], None]] = []
        # Nodes first ticked after construction (subtrees added at run time) are registered then.
        self.on_new_node: list[Callable[[py_trees.behaviour.Behaviour], None]] = []

    def tick(self) -> Status:
        """One tick of the whole tree; returns the root's status."""
        now = self.clock.now
        last = self.last
        changed = []
        for node in self.root.tick():
            s = node.status
            old = last.get(node)
            if old is None:  # added at run time (an operator's task subtree)
                old = self._register(node)
            if old is not s:
                changed.append((node, old, s))
                last[node] = s
        self.count += 1
        for node, old, new in changed:
            self._transition(now, node, old, new)
        if self._open:
            for node in [n for n in self._open if n.status is not Status.RUNNING]:
                self._close(node, now)  # stopped by a parent after its own tick
        return self.root.status

    def _register(self, node: py_trees.behaviour.Behaviour) -> Status:
        self.nodes.append(node)
        self.last[node] = Status.INVALID
        if getattr(node, "is_task", False):
            self.tasks.append(node)
            self._task_set.add(node)
        for fn in self.on_new_node:
            fn(node)
        return Status.INVALID

    def _transition(self, now: float, node, old: Status, new: Status) -> None:
        is_task = node in self._task_set
        if is_task:
            if new is Status.RUNNING and node not in self._open:
                self._open[node] = now
            elif new is not Status.RUNNING:
                if node in self._open:
                    self._close(node, now)
                else:
                    self.durations.setdefault(node.name, 0.0)
        if log.isEnabledFor(logging.INFO if is_task else logging.DEBUG):
            why = reason_of(node) or node.feedback_message
            log.log(logging.INFO if is_task else logging.DEBUG, "t=%.2f %s: %s -> %s%s", now, node.name,
                    old.value, new.value, f" ({why})" if why and new is not Status.RUNNING else "")
        for fn in self.on_change:
            fn(now, node, old, new)

    def _close(self, node, now: float) -> None:
        t0 = self._open.pop(node)
        self.durations[node.name] = self.durations.get(node.name, 0.0) + (now - t0)

    def close_all(self) -> None:
        """End the timing of tasks still open (the run is over)."""
        now = self.clock.now
        for node in list(self._open):
            self._close(node, now)

    # --- introspection -------------------------------------------------------------------------
    def snapshot(self) -> list[NodeStatus]:
        return [NodeStatus(d, n.name, type(n).__name__, self.last[n], n.status, reason_of(n) or n.feedback_message)
                for d, n in walk(self.root)]

    def render(self) -> str:
        """The tree as text, one node a line, with its real last status and message."""
        lines = []
        for row in self.snapshot():
            now = "" if row.current is row.status else f" (now {row.current.value})"
            msg = f"  -- {row.message}" if row.message else ""
            lines.append(f"{'    ' * row.depth}[{STATUS_MARK[row.status]}] {row.name} <{row.kind}> "
                         f"{row.status.value}{now}{msg}")
        return "\n".join(lines)

    def running_tasks(self) -> list[str]:
        """Names of the innermost tasks running now (a parallel can have several)."""
        running = [n for n in self.tasks if n.status is Status.RUNNING]
        inner = []
        for n in running:
            if not any(m is not n and _is_ancestor(n, m) for m in running):
                inner.append(n.name)
        return inner

    def failure_reason(self) -> str | None:
        """Why the root failed: the deepest reason along the chain of failed nodes."""
        return failure_reason(self.root)


def failure_reason(root: py_trees.behaviour.Behaviour) -> str | None:
    """Why ``root`` failed: the deepest reason along its chain of failed nodes (None: not failed)."""
    node = root
    if node.status is not Status.FAILURE:
        return None
    reason = None
    while node is not None and node.status is Status.FAILURE:
        r = reason_of(node)
        if r:
            reason = f"{node.name}: {r}"
        nxt = None
        if isinstance(node, py_trees.decorators.Decorator):
            nxt = node.decorated
        elif isinstance(node, py_trees.composites.Composite):
            cc = node.current_child
            if cc is not None and cc.status is Status.FAILURE:
                nxt = cc
            else:
                nxt = next((c for c in node.children if c.status is Status.FAILURE), None)
        node = nxt if nxt is not None and nxt.status is Status.FAILURE else None
    return reason or f"{root.name} failed"




def _is_ancestor(node, other) -> bool:
    p = other.parent
    while p is not None:
        if p is node:
            return True
        p = p.parent
    return False
