"""The simulator: scenarios and their families, the radio channel and its compiled kernels, the
batched environment, ECT accounting and the one episode loop (`rollout`)."""
