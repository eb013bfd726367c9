"""Where each bus goes in the one-line diagram: a layered layout of the network's tree.

x is a bus's depth (branches from the substation), y its row. The substation's longest path
is row 0, so the feeder's main line is straight; every lateral starts a new row one step down
and runs on as far as its own longest path goes. Each row is one path with strictly growing
depth, so no two buses share a position.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def children_of(n_bus: int, from_bus: Sequence[int], to_bus: Sequence[int]) -> list[list[int]]:
    """Each bus's downstream buses, in ascending order, of a radial network rooted at bus 0
    whose branches run ``from_bus[l] -> to_bus[l]`` away from the substation. ValueError,
    naming the branch or bus, for anything that is not such a tree."""
    if n_bus < 1:
        raise ValueError(f"n_bus: a network has at least one bus (got {n_bus})")
    if len(from_bus) != len(to_bus):
        raise ValueError(f"from_bus/to_bus: {len(from_bus)} and {len(to_bus)} ends")
    parent = [-1] * n_bus
    children: list[list[int]] = [[] for _ in range(n_bus)]
    for line, (a, b) in enumerate(zip(from_bus, to_bus, strict=True)):
        a, b = int(a), int(b)
        if not (0 <= a < n_bus and 0 <= b < n_bus) or a == b:
            raise ValueError(f"branch {line}: ({a}, {b}) must join two of the {n_bus} buses")
        if b == 0 or parent[b] != -1:
            raise ValueError(f"branch {line}: bus {b} already has an upstream bus (not radial)")
        parent[b] = a
        children[a].append(b)
    reached, frontier = {0}, [0]
    while frontier:
        for c in children[frontier.pop()]:
            reached.add(c)
            frontier.append(c)
    if len(reached) != n_bus:
        missing = sorted(set(range(n_bus)) - reached)
        raise ValueError(f"from_bus/to_bus: buses {missing[:5]} not reached from bus 0")
    return [sorted(c) for c in children]


def one_line_layout(n_bus: int, from_bus: Sequence[int], to_bus: Sequence[int]) -> np.ndarray:
    """[n_bus, 2] positions (depth, row) of the buses of a radial network rooted at bus 0."""
    children = children_of(n_bus, from_bus, to_bus)
    height = [0] * n_bus  # longest path below each bus, in branches
    order = [0]
    for bus in order:  # breadth-first: every bus after its parent
        order.extend(children[bus])
    for bus in reversed(order):
        height[bus] = max((height[c] + 1 for c in children[bus]), default=0)
    pos = np.zeros((n_bus, 2))
    next_row = 1
    stack = [(0, 0, 0)]  # (bus, depth, row)
    while stack:
        bus, depth, row = stack.pop()
        pos[bus] = depth, row
        if not children[bus]:
            continue
        main = max(children[bus], key=lambda c: (height[c], -c))
        laterals = [c for c in children[bus] if c != main]
        rows = list(range(next_row, next_row + len(laterals)))
        next_row += len(laterals)
        # the main line is laid first, then each lateral from its row (stack: last in, first out)
        for c, r in reversed(list(zip(laterals, rows, strict=True))):
            stack.append((c, depth + 1, r))
        stack.append((main, depth + 1, row))
    return pos
