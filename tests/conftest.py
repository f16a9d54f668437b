"""Shared test settings."""

import torch

# The networks under test are tiny: intra-op threads only add contention (on a busy
# 2-core machine a training step is several times slower with 2 threads than with 1).
torch.set_num_threads(1)
