"""Shared test settings."""

import torch

# The test networks are tiny: one intra-op thread is faster than two on a 2-core machine and does not stall when
# the other core is busy.
torch.set_num_threads(1)
