"""harvest_core: the science of harvest. It knows nothing of HTTP, SQL or queues.

Subpackages, lowest layer first: `sim` (scenarios, channel, batched env, accounting, the one
rollout), `policies` (bundle files, the network, imports), `attacks` (one protocol, one module
per attack or disruption), `verify` (bound propagation), `evaluation` (the evaluator, report,
gate, radius, cost model), `planning` (planner, A*, DDQN) and `training` (PPO, SR²L).
"""

__version__ = "0.1.0"
