"""Processors of the plugin types: lerobot's own pi0.5 / pi0 pipelines (pruning changes no input or output).

A checkpoint folder carries its own ``policy_preprocessor.json`` / ``policy_postprocessor.json``, which
lerobot loads instead of calling these; they are used when a policy is built without one (training).
"""

from __future__ import annotations

from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors
from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors

make_pi05_geoscaffold_pre_post_processors = make_pi05_pre_post_processors
make_pi0_geoscaffold_pre_post_processors = make_pi0_pre_post_processors
