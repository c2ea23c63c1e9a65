"""The whole-call CUDA graph fields shared by both plugin configs (``--policy.cuda_graph=true``)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class GraphFields:
    """Config fields of the whole-call CUDA graph (``capture_sample_actions``), the fast path without
    ``torch.compile``: ``--policy.cuda_graph=true`` on lerobot's command line.

    With ``cuda_graph`` the policy's ``sample_actions`` (image encode, the prefill pruned or not, every denoise
    step) is captured on its first CUDA call per shape and replayed afterwards; CPU calls and RTC run eagerly.
    ``cuda_graph_compile_blocks`` also records inductor-compiled SigLIP layers, MLPs and norms (``compile_blocks``
    of ``capture_sample_actions``). ``cuda_graph_images_together`` records one vision-tower pass over every camera
    slot the call encodes instead of one per slot (``encode_images_together``): the same features to float rounding
    (another GEMM shape may pick another kernel), a 1.18x faster B = 1 call on an H200 (README).
    ``cuda_graph_merge_projections`` records the action expert's q / k / v and gate / up projections as one GEMM
    each (``merge_projections``; equal to rounding, 540 fewer kernels in a 10-step call: 1.7 ms off a B = 1 call on
    an H100, README); ``"all"`` also the prefill language model's and SigLIP's (``merge_projections="all"``:
    0.3 ms more off the pruned B = 1 calls' encode and prefill on an H100, README). ``cuda_graph_compile_layers``
    (with ``cuda_graph_compile_blocks``) compiles every Gemma decoder layer whole but for its attention
    (``compile_layers``): with the time conditioning served by step, the fastest call we measured (README,
    session 54). It is an alternative to lerobot's ``compile_model``, not an addition: the graph would shadow
    the compiled call, so giving both is an error.
    """

    cuda_graph: bool = False
    cuda_graph_compile_blocks: bool = False
    cuda_graph_images_together: bool = False
    cuda_graph_merge_projections: bool | str = False  # True / "expert", "all"
    cuda_graph_compile_layers: bool = False

    def validate_graph_fields(self) -> None:
        """Raise TypeError / ValueError naming the field."""
        for name in ("cuda_graph", "cuda_graph_compile_blocks", "cuda_graph_images_together",
                     "cuda_graph_compile_layers"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name} must be a bool, got {getattr(self, name)!r}")
        merge = self.cuda_graph_merge_projections
        if not isinstance(merge, (bool, str)):
            raise TypeError(f"cuda_graph_merge_projections must be a bool, 'expert' or 'all', got {merge!r}")
        if isinstance(merge, str) and merge not in ("expert", "all"):
            raise ValueError(f"cuda_graph_merge_projections must be a bool, 'expert' or 'all', got {merge!r}")
        if self.cuda_graph_compile_blocks and not self.cuda_graph:
            raise ValueError("cuda_graph_compile_blocks needs cuda_graph=true")
        if self.cuda_graph_compile_layers and not self.cuda_graph_compile_blocks:
            raise ValueError("cuda_graph_compile_layers needs cuda_graph_compile_blocks=true")
        for name in ("cuda_graph_images_together", "cuda_graph_merge_projections"):
            if getattr(self, name) and not self.cuda_graph:
                raise ValueError(f"{name} needs cuda_graph=true")
        if self.cuda_graph and getattr(self, "compile_model", False):
            raise ValueError("give cuda_graph or compile_model, not both: the whole-call graph replays the "
                             "uncompiled sample_actions and would shadow lerobot's compiled one")
