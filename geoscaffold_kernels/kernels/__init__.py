"""Triton kernels (imported lazily by ``geoscaffold_kernels.launch``)."""
