"""PPO training of harvesting policies (paper Sec. II-B, III): pure, tested pieces (GAE,
clipped losses, rewards, SR²L smoothing) and the loop that ties them together (`ppo.train`)."""

from typing import Literal, get_args

# Here rather than in rewards.py, so that the CLI can list them without importing torch.
PenaltyKind = Literal["lagrangian", "large", "none"]
PENALTIES: tuple[str, ...] = get_args(PenaltyKind)
