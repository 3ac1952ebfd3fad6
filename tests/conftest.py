"""Shared test set-up: one intra-op thread (small ops are much faster on a contended machine,
and results do not depend on the thread count)."""

import torch

torch.set_num_threads(1)
