"""Tools around lerobot policies for the tests, the CLI and the benchmarks, not for pruning itself: random-weight
pi0.5 / pi0 / pi0-FAST builders at reduced or full size (``build``, ``build_pi0_fast``), synthetic batches
(``inputs``) and per-stage timing of ``sample_actions`` (``timing``). The integration
(``geoscaffold_kernels.integrations.lerobot``) never imports this package. lerobot is imported lazily.
"""
