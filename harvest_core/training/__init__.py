"""PPO training of harvesting policies (paper Sec. II-B, III): pure, tested pieces (GAE,
clipped losses, rewards, SR²L smoothing) and the loop that ties them together (`ppo.train`)."""
