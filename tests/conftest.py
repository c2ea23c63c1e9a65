"""Test-session setup.

Without a GPU, Triton kernels run in Triton's CPU interpreter: ``TRITON_INTERPRET=1`` must be set
before triton decorates the kernels, so it is set here, before any test module imports the package.
"""

import os

import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")
