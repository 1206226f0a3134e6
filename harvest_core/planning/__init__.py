"""Baselines and optimality gaps (SPEC v2 §4, §7, §8): a proved lower bound on the ECT
(`bounds`), an open-loop trajectory planner (`optimize`), the paper's A* on the lattice of
moves (`astar`) and Double DQN (`ddqn`). Every plan they return is re-scored by the exact
simulator (`harvest_core.sim.simulate`), so their numbers mean what an evaluation's numbers mean."""
