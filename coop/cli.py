"""`coop`: the command line. One subcommand per role, plus the local launcher and the researcher's tools."""

from __future__ import annotations

import argparse
import os
import sys
import threading
import traceback
from pathlib import Path

from common.threads import one_blas_thread

one_blas_thread()  # before anything imports numpy (common/threads.py says why)

from common.config import ConfigError, add_config_args, load_toml, resolve  # noqa: E402
from common.extras import MissingExtra, require  # noqa: E402
from common.log import add_log_level, set_level  # noqa: E402
from common.transport import install_stop_handlers  # noqa: E402

COMPONENT_SECTIONS = {
    "train": ["run", "env", "zenoh", "actor", "replay", "learner"],
    "replay": ["run", "env", "zenoh", "replay"],
    "learner": ["run", "env", "zenoh", "replay", "learner"],
    "actor": ["run", "env", "zenoh", "actor"],
    "router": ["zenoh"],
}

HELP = {
    "train": "Train on one machine: replay server, learner and N actors as separate processes over Zenoh on loopback.",
    "replay": "Run the replay server (episodes in, HER batches out).",
    "learner": "Run the DDPG learner (add --with-replay to host the replay server in the same process).",
    "actor": "Run one actor process.",
    "router": "Run a Zenoh router for multi-machine runs.",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="coop", description="coop-rl: distributed DDPG + HER over Eclipse Zenoh.")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, sections in COMPONENT_SECTIONS.items():
        p = sub.add_parser(name, help=HELP[name], description=HELP[name])
        p.add_argument("--config", help="TOML file with any of the flags below (flags override it).")
        add_log_level(p)
        if name == "learner":
            p.add_argument("--with-replay", action="store_true", help="Host the replay server in this process.")
        if name == "router":
            p.add_argument("--open-run", action=argparse.BooleanOptionalAction, default=False,
                           help="Listen beyond loopback without authentication (anyone who reaches it may join). "
                           "Default: refuse to start so, unless --zenoh-config authenticates (`coop credentials`).")
        add_config_args(p, sections)
    _add_tool_parsers(sub)
    return parser


def _apply_log_level(args: argparse.Namespace) -> None:
    level = getattr(args, "log_level", None)
    level = getattr(level, "value", level)  # a tool's flags wrap their defaults (coop/tool_flags.py)
    if level:
        set_level(level)


def _add_tool_parsers(sub) -> None:
    from coop import credentials_cmd, eval_cmd, plot_cmd, pretrain_cmd, status_cmd
    from coop.tool_flags import register_tool

    for module in (eval_cmd, status_cmd, plot_cmd, pretrain_cmd, credentials_cmd):
        register_tool(sub, module)


def _resolve(args: argparse.Namespace) -> dict:
    toml = load_toml(args.config) if args.config else {}
    cfgs = resolve(COMPONENT_SECTIONS[args.command], args, toml)
    if args.command in STANDALONE_ROLES:
        _default_to_client(cfgs["zenoh"], args, toml)
    return cfgs


STANDALONE_ROLES = ("replay", "learner", "actor")


def _default_to_client(z, args: argparse.Namespace, toml: dict) -> None:
    """Standalone roles are clients of a router unless told otherwise (`--mode`, the TOML's or the Zenoh file's mode,
    or `--listen`: a listener is a peer): a peer would listen on every interface and open direct links that bypass
    the router's access control."""
    from common.transport import zenoh_file_sets

    in_toml = "mode" in toml or "mode" in toml.get("zenoh", {})
    if args.mode is None and not in_toml and not z.listen and not zenoh_file_sets(z.zenoh_config, "mode"):
        z.mode = "client"


def require_extras(command: str, cfgs: dict) -> None:
    """MissingExtra when this install lacks an extra that `command` with these configs needs (common/extras.py): said
    here, before any process starts, rather than as a child's traceback."""
    if command in ("train", "learner"):
        require("learner")
    env = cfgs.get("env")
    if env is not None and env.env.startswith("robosuite:"):
        require("robosuite")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _apply_log_level(args)
    if args.command not in COMPONENT_SECTIONS:
        return int(args.func(args) or 0)  # a tool: coop/tool_flags.py says a missing extra the same way
    try:
        cfgs = _resolve(args)
    except ConfigError as e:
        parser.exit(2, f"coop {args.command}: error: {e}\n")
    try:
        require_extras(args.command, cfgs)
    except MissingExtra as e:
        parser.exit(2, f"coop {args.command}: {e}\n")
    stop = threading.Event()
    install_stop_handlers(stop)
    if args.command in ("replay", "learner", "actor"):
        from coop.lifeline import watch_parent

        watch_parent(stop)  # a child of `coop train`: stop when the launcher dies (coop/lifeline.py)
    try:
        if args.command == "train":
            from coop.launcher import train

            return train(cfgs, stop)
        run_id = cfgs["run"].run_id or "default" if "run" in cfgs else "default"
        if args.command == "replay":
            from coop.components import run_replay

            run_replay(cfgs, run_id, stop)
        elif args.command == "learner":
            from coop.components import run_learner

            run_dir = Path(cfgs["run"].run_dir or os.path.join("runs", run_id))
            run_learner(cfgs, run_id, run_dir, stop, with_replay=args.with_replay)
        elif args.command == "actor":
            from coop.components import run_actor

            run_actor(cfgs, run_id, stop)
        elif args.command == "router":
            from coop.components import run_router

            run_router(cfgs, stop, open_run=args.open_run)
        return 0
    except KeyboardInterrupt:
        return 130
    except (ValueError, TimeoutError, RuntimeError, FileNotFoundError) as e:
        print(f"coop {args.command}: error: {e}", file=sys.stderr, flush=True)
        if os.environ.get("COOP_DEBUG"):
            traceback.print_exc()
        return 1


if __name__ == "__main__":
    sys.exit(main())
