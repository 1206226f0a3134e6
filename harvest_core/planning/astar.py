"""The paper's A* on the lattice of moves (Sec. IV), and an improved version.

Graph: a node is the state after n steps (positions, collected data); each agent moves
north, east, south or west by rho_max, or hovers, so a node has 5^M children, all made at
once by one batched `BatchedEnv.step` (the exact dynamics: channel integral, bounds, the
termination rule). The cost of a finished episode is its ECT, N + hover_time + travel_time;
the path cost so far is g = n.

Heuristic (the paper's): the larger of the time to fly straight home at full speed and the
time to finish the data at the maximal rate,

    h = max( max_j |p_j - final_j| / rho_max ,  max_i (D_i - d_i) / (M B_i log2(1 + K_i/h^2)) ).

It is admissible for the same reasons as the lower bound of `bounds.py` (from this node on),
so the first finished node A* pops is optimal on the lattice. A node is finished when the
episode is done (the termination rule) or at max_steps (its ECT then includes the hover time).

When the time limit runs out before that, A* returns, as the paper did, the best plan it has
seen "in terms of ECT": over every node generated, the least n + hover_time + travel_time,
i.e. what the accounting would charge if the episode ended there. The plan returned is that
node's path, re-scored by the simulator (which hovers after the last action until done).

`improved=True` adds what plain A* on this graph lacks:
- duplicate detection: the same positions, the same data, and no earlier: already seen;
- dominance pruning: a node is discarded when a node seen at the same positions has
  collected at least as much of every target no later (it can do all this one can, sooner).
The pruning keeps optimality: a dominated node's best completion is never better than its
dominator's (same moves from the same place harvest at least as much, no later).
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch

from harvest_core.planning.bounds import max_rate
from harvest_core.sim.env import DTYPE, BatchedEnv, EnvState
from harvest_core.sim.scenario import Scenario

# Per agent: (rho, alpha) of north, east, south, west, hover, with rho = rho_max (0 for hover).
MOVES: tuple[tuple[float, float], ...] = (
    (1.0, math.pi / 2),
    (1.0, 0.0),
    (1.0, -math.pi / 2),
    (1.0, math.pi),
    (0.0, 0.0),
)
MOVE_NAMES = ("north", "east", "south", "west", "hover")


class SearchResult(NamedTuple):
    actions: list[list[tuple[float, float]]]  # the plan, polar actions per step and agent
    estimate: float  # its ECT as the search accounted it (re-score with `simulate`)
    optimal: bool  # True when A* popped a finished node: the lattice optimum
    expanded: int
    generated: int
    pruned: int  # children discarded as duplicates or dominated (improved only)
    cpu_s: float  # CPU seconds the search took


class _Node(NamedTuple):
    positions: np.ndarray  # (M, 2)
    collected: np.ndarray  # (T,)
    steps: int
    parent: int  # index in the node table, -1 for the root
    move: int  # joint move index that led here


def joint_moves(n_agents: int, rho_max: float) -> tuple[torch.Tensor, torch.Tensor]:
    """All 5^M joint moves as (rho, alpha) tensors of shape (5^M, M)."""
    combos = list(itertools.product(range(len(MOVES)), repeat=n_agents))
    rho = torch.tensor([[MOVES[c][0] * rho_max for c in combo] for combo in combos], dtype=DTYPE)
    alpha = torch.tensor([[MOVES[c][1] for c in combo] for combo in combos], dtype=DTYPE)
    return rho, alpha


class _Dominance:
    """Per lattice position, the (steps, collected) of the nodes kept there, to discard a
    child that one of them dominates (no later, at least as much of every target)."""

    def __init__(self) -> None:
        self.seen: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def admit(self, key: bytes, steps: int, collected: np.ndarray) -> bool:
        entry = self.seen.get(key)
        if entry is None:
            self.seen[key] = (np.array([steps]), collected[None, :].copy())
            return True
        kept_steps, kept_data = entry
        dominated = (kept_steps <= steps) & (kept_data >= collected - 1e-12).all(axis=1)
        if bool(dominated.any()):
            return False
        # The newcomer may dominate some of the kept ones: drop them, keep it.
        stale = (kept_steps >= steps) & (kept_data <= collected + 1e-12).all(axis=1)
        self.seen[key] = (np.append(kept_steps[~stale], steps), np.vstack([kept_data[~stale], collected]))
        return True


def astar(
    scenario: Scenario,
    *,
    time_limit: float = 60.0,
    improved: bool = False,
    max_nodes: int = 2_000_000,
    progress: Callable[[str], None] | None = None,
) -> SearchResult:
    """A* over the lattice (see the module docstring). Deterministic but for the time limit."""
    say = progress or (lambda message: None)
    # CPU seconds of this process, as the planner's limit (see optimize.plan).
    started = time.process_time()
    deadline = started + time_limit
    m = scenario.n_agents
    rho, alpha = joint_moves(m, scenario.rho_max)
    branching = rho.shape[0]
    env = BatchedEnv(scenario, branching, completion_times=False)
    st = env.tensors
    finals = st.finals.numpy()
    data = st.data.numpy()
    best_rates = np.array([m * max_rate(t.bandwidth, t.k, scenario.height) for t in scenario.targets])

    def heuristic(positions: np.ndarray, collected: np.ndarray) -> np.ndarray:
        """positions (B, M, 2), collected (B, T) -> (B,)"""
        travel = np.linalg.norm(positions - finals, axis=-1).max(axis=-1) / scenario.rho_max
        data_time = (np.clip(data - collected, 0.0, None) / best_rates).max(axis=-1)
        return np.maximum(travel, data_time)

    root = env.initial_state()
    nodes: list[_Node] = [_Node(root.positions[0].numpy(), root.collected[0].numpy(), 0, -1, -1)]
    open_heap: list[tuple[float, int, int]] = [
        (float(heuristic(nodes[0].positions[None], nodes[0].collected[None])[0]), 0, 0)
    ]
    dominance = _Dominance() if improved else None
    if dominance is not None:
        dominance.admit(nodes[0].positions.tobytes(), 0, nodes[0].collected)
    incumbent, incumbent_node = math.inf, 0
    finished: dict[int, float] = {}  # node -> its exact ECT, for nodes whose episode ended
    expanded = pruned = 0
    goal = -1

    while open_heap and len(nodes) < max_nodes:
        _, _, index = heapq.heappop(open_heap)
        if index in finished:  # popped before any cheaper open node: the lattice optimum
            goal = index
            break
        if expanded and time.process_time() > deadline:  # the root is always expanded
            break
        node = nodes[index]
        expanded += 1
        state = EnvState(
            positions=torch.from_numpy(node.positions).expand(branching, -1, -1).clone(),
            collected=torch.from_numpy(node.collected).expand(branching, -1).clone(),
            steps=torch.full((branching,), node.steps, dtype=torch.int64),
            done=torch.zeros(branching, dtype=torch.bool),
            completion_time=torch.full((branching, data.shape[0]), math.nan, dtype=DTYPE),
        )
        result = env.step(state, rho, alpha)
        child = result.state
        ect = env.outcome(child).ect.numpy()
        ended = (result.terminated | result.truncated).numpy()
        positions, collected = child.positions.numpy(), child.collected.numpy()
        h = heuristic(positions, collected)
        steps = node.steps + 1
        for c in range(branching):
            # Rounded so that float noise in a bounds clamp cannot split one lattice point in two.
            if dominance is not None and not dominance.admit(np.round(positions[c], 9).tobytes(), steps, collected[c]):
                pruned += 1
                continue
            nodes.append(_Node(positions[c].copy(), collected[c].copy(), steps, index, c))
            child_index = len(nodes) - 1
            if ect[c] < incumbent:
                incumbent, incumbent_node = float(ect[c]), child_index
            if ended[c]:
                finished[child_index] = float(ect[c])
                priority = float(ect[c])  # a finished episode's exact cost
            else:
                priority = steps + float(h[c])
            # Ties: deeper first, a standard A* tie-break that reaches finished nodes sooner.
            heapq.heappush(open_heap, (priority, -steps, child_index))
        if expanded % 2000 == 0:
            say(
                f"astar{' (improved)' if improved else ''}: {expanded} expanded, {len(nodes)} nodes, best ECT "
                f"seen {incumbent:.4f}, open f {priority:.4f}"
            )
    chosen = goal if goal >= 0 else incumbent_node
    actions = []
    walk = chosen
    while nodes[walk].parent >= 0:
        combo = nodes[walk].move
        actions.append([(float(rho[combo, j]), float(alpha[combo, j])) for j in range(m)])
        walk = nodes[walk].parent
    actions.reverse()
    estimate = finished[goal] if goal >= 0 else incumbent
    return SearchResult(actions, estimate, goal >= 0, expanded, len(nodes), pruned, time.process_time() - started)
