"""Suite-wide settings."""

import torch

# One intra-op thread per test process: the suite runs on 2 shared cores, where torch's
# default of one thread per core oversubscribes them and makes small kernels far slower.
torch.set_num_threads(1)
