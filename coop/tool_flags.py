"""Flags of the researcher's tools (`coop eval`, `coop status`, `coop plot`, ...) and the run directory they read.

Each tool lives in its own module (`coop.eval_cmd`, `coop.status_cmd`, `coop.plot_cmd`) with an `add_parser(sub)`
that defines its flags and a `run(args) -> int`; `coop.cli` registers them through `register_tool`. Those modules
import their heavy dependencies (torch, zenoh, matplotlib, simulators) inside `run`, so building the `coop` parser
stays fast for every subcommand. Like every subcommand, each tool takes `--config FILE`: a TOML file with any of its
flags (flat, or under a table named after the tool), which flags given on the command line override.
"""

from __future__ import annotations

import argparse
import os
import sys

from common.extras import MissingExtra


def register_tool(sub, module) -> None:
    """Add `module`'s subcommand (its `add_parser(sub)`) with `--config FILE`; its `func` runs `module.run`."""
    parser = module.add_parser(sub)
    parser.add_argument("--config", help="TOML file with any of the flags above (flags override it).")
    from common.log import add_log_level

    add_log_level(parser)
    _mark_defaults(parser)
    parser.set_defaults(func=_with_config(parser, module.run))


class _Default:
    """A flag's default, wrapped so that a value given on the command line (even one equal to the default) can be
    told apart from one left unset, which a config file may fill."""

    def __init__(self, value) -> None:
        self.value = value

    def __repr__(self) -> str:
        return repr(self.value)


def _mark_defaults(parser: argparse.ArgumentParser) -> None:
    for action in parser._actions:
        # 'append' flags copy their default before appending to it: they stay None when unset.
        if action.dest != "help" and not isinstance(action, argparse._AppendAction):
            action.default = _Default(action.default)


def _with_config(parser: argparse.ArgumentParser, run):
    def func(args: argparse.Namespace) -> int:
        try:
            apply_config_file(parser, args, args.config.value if isinstance(args.config, _Default) else args.config)
        except ValueError as e:
            parser.exit(2, f"{parser.prog}: error: {e}\n")
        try:
            return int(run(args) or 0)
        except KeyboardInterrupt:
            return 130
        except MissingExtra as e:  # common/extras.py: one line, exit 2
            parser.exit(2, f"{parser.prog}: {e}\n")
        except (ValueError, FileNotFoundError, RuntimeError, TimeoutError) as e:
            if os.environ.get("COOP_DEBUG"):
                raise
            print(f"{parser.prog}: error: {e}", file=sys.stderr, flush=True)
            return 1

    return func


def apply_config_file(parser: argparse.ArgumentParser, args: argparse.Namespace, path: str | None) -> None:
    """Fill every flag left unset from the TOML file at `path` (if any), else from its default. Keys may be flat or
    under a table named after the tool; a key that is no flag of this tool is an error."""
    from common.config import ConfigError, load_toml

    flat: dict = {}
    if path:
        data = load_toml(path)
        name = parser.prog.split()[-1]
        flat = {k.replace("-", "_"): v for k, v in data.items() if not isinstance(v, dict)}
        table = data.get(name)
        flat.update({k.replace("-", "_"): v for k, v in (table if isinstance(table, dict) else {}).items()})
    actions = {a.dest: a for a in parser._actions if a.dest not in ("help", "config")}
    for key in flat:
        if key not in actions:
            raise ConfigError(f"{key}: not a flag of {parser.prog}")
    for dest, action in actions.items():
        current = getattr(args, dest, None)
        unset = isinstance(current, _Default) or (current is None and isinstance(action, argparse._AppendAction))
        if not unset:
            continue
        if dest not in flat:
            setattr(args, dest, current.value if isinstance(current, _Default) else current)
            continue
        value = flat[dest]
        if action.type is not None and not isinstance(value, list):
            try:
                value = action.type(value)
            except (TypeError, ValueError):
                raise ConfigError(f"{dest}: {value!r} is not a valid value") from None
        if isinstance(action, argparse._AppendAction) and isinstance(value, str):
            value = [value]
        if action.choices is not None and value not in action.choices:
            raise ConfigError(f"{dest}: must be one of {', '.join(map(str, action.choices))}, got {value!r}")
        setattr(args, dest, value)
    if isinstance(args.config, _Default):
        args.config = args.config.value


def read_run_config(run_dir: str) -> dict:
    """The resolved configs (`RunConfig`, `EnvConfig`, ...) a run wrote to RUN_DIR/config.toml, by section name."""
    from pathlib import Path

    from common.config import SECTIONS, load_toml, resolve

    path = Path(run_dir) / "config.toml"
    if not path.exists():
        raise FileNotFoundError(f"run-dir: no config.toml in {run_dir}")
    data = load_toml(path)
    return resolve([s for s in SECTIONS if s in data], None, data)
