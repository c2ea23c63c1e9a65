"""lerobot's async policy server, accepting the plugin types pi05_geoscaffold / pi0_geoscaffold.

    geoscaffold serve --host=0.0.0.0 --port=8080
    python -m lerobot.async_inference.robot_client --policy_type=pi05_geoscaffold \
        --pretrained_name_or_path=./pi05_gs ...   # a folder written by geoscaffold wrap-checkpoint

This is lerobot's own server (lerobot.async_inference.policy_server.serve, unmodified). lerobot's server
loads no plugins and accepts only the policy types of its hard-coded SUPPORTED_POLICIES list; this command
imports the installed lerobot plugins (register_third_party_plugins, as lerobot's other commands do), adds
the two plugin types to that list, and starts the server. The options are the server's own.

The robot client sends only a policy type and a checkpoint path, so the pruning settings of a served
policy are those in the checkpoint's config.json: wrap one folder per setting (``geoscaffold
wrap-checkpoint SRC DST --ratio 0.8 --cuda-graph`` also serves it from the whole-call CUDA graph).
"""

from __future__ import annotations

import argparse
from types import ModuleType
from typing import Any

# PolicyServerConfig's fields (lerobot 0.6.1); None leaves lerobot's default
SERVER_OPTIONS: dict[str, tuple[type, str]] = {
    "host": (str, "host address to bind (lerobot's default localhost)"),
    "port": (int, "port to bind (default 8080)"),
    "fps": (int, "control frequency of the robot (default 30)"),
    "inference_latency": (float, "target inference latency in seconds"),
    "obs_queue_timeout": (float, "timeout of the observation queue in seconds"),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    for name, (kind, help_) in SERVER_OPTIONS.items():
        p.add_argument(f"--{name}", type=kind, default=None, help=help_)


def prepare_policy_server() -> ModuleType:
    """Import lerobot's installed plugins, accept the plugin types in lerobot's server; its module.

    ``SUPPORTED_POLICIES`` is extended in place: ``policy_server`` holds the same list object.
    """
    from lerobot.async_inference import constants
    from lerobot.utils.import_utils import register_third_party_plugins

    from geoscaffold_kernels.cli._plugin import import_plugin

    register_third_party_plugins()
    plugin = import_plugin()
    constants.SUPPORTED_POLICIES.extend(t for t in plugin.BASE_TYPES if t not in constants.SUPPORTED_POLICIES)
    from lerobot.async_inference import policy_server

    return policy_server


def server_config(args: argparse.Namespace) -> Any:
    from lerobot.async_inference.configs import PolicyServerConfig

    given = {name: getattr(args, name) for name in SERVER_OPTIONS if getattr(args, name) is not None}
    try:
        return PolicyServerConfig(**given)
    except ValueError as error:
        from geoscaffold_kernels.cli._common import CLIError

        raise CLIError(str(error), prog="geoscaffold serve") from None


def run(args: argparse.Namespace) -> int:
    policy_server = prepare_policy_server()
    # draccus.wrap passes a config instance through untouched instead of parsing sys.argv
    policy_server.serve(server_config(args))
    return 0
