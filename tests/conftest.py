"""Shared test set-up: one intra-op thread (small ops are much faster on a contended machine,
and results do not depend on the thread count)."""

import os

import torch

torch.set_num_threads(1)

# Property-based tests (hypothesis, the `dev` extra): a small budget by default, for CI; set
# HYPOTHESIS_PROFILE=nightly for at least 2000 generated cases per property.
try:
    from hypothesis import settings
except ImportError:  # the fuzz tests skip themselves without it
    pass
else:
    settings.register_profile("ci", max_examples=30, deadline=None, print_blob=True)
    settings.register_profile("nightly", max_examples=2000, deadline=None, print_blob=True)
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
