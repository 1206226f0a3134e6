from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    # 2 shared cores: torch's intra-op threads on a policy's tiny matrices make each forward
    # pass ~100x slower under contention (20 ms vs 0.12 ms measured). One thread is also what
    # the CLI and the workers use, so reports are bit-identical to theirs.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
