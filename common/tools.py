"""The researcher's tools: `coop eval`, `coop status`, `coop plot` (registered into the `coop` parser).

Each tool lives in its own module (`common.eval_cmd`, `common.status_cmd`, `common.plot_cmd`) with an
`add_parser(sub)` that defines its flags and a `run(args) -> int`. Those modules import their heavy dependencies
(torch, zenoh, matplotlib, simulators) inside `run`, so building the `coop` parser stays fast for every subcommand.
Like every subcommand, each tool takes `--config FILE`: a TOML file with any of its flags (flat, or under a table
named after the tool), which flags given on the command line override.
"""

from __future__ import annotations

import argparse
import os
import sys


def add_parsers(sub) -> None:
    """Register the tool subcommands; each sets `func` to a callable taking the parsed args."""
    from common import eval_cmd, plot_cmd, status_cmd

    for module in (eval_cmd, status_cmd, plot_cmd):
        parser = module.add_parser(sub)
        parser.add_argument("--config", help="TOML file with any of the flags above (flags override it).")
        parser.set_defaults(func=_with_config(parser, module.run))


def _with_config(parser: argparse.ArgumentParser, run):
    def func(args: argparse.Namespace) -> int:
        if args.config:
            try:
                apply_config_file(parser, args, args.config)
            except ValueError as e:
                parser.exit(2, f"{parser.prog}: error: {e}\n")
        try:
            return int(run(args) or 0)
        except KeyboardInterrupt:
            return 130
        except (ValueError, FileNotFoundError, RuntimeError, TimeoutError) as e:
            if os.environ.get("COOP_DEBUG"):
                raise
            print(f"{parser.prog}: error: {e}", file=sys.stderr, flush=True)
            return 1

    return func


def apply_config_file(parser: argparse.ArgumentParser, args: argparse.Namespace, path: str) -> None:
    """Fill the flags left at their defaults from a TOML file; a key that is no flag of this tool is an error."""
    from common.config import ConfigError, load_toml

    data = load_toml(path)
    name = parser.prog.split()[-1]
    flat = {k: v for k, v in data.items() if not isinstance(v, dict)}
    flat.update(data.get(name, {}) if isinstance(data.get(name), dict) else {})
    dests = {a.dest: a for a in parser._actions if a.dest not in ("help", "config", "func")}
    for key, value in flat.items():
        dest = key.replace("-", "_")
        if dest not in dests:
            raise ConfigError(f"{key}: not a flag of {parser.prog}")
        if getattr(args, dest, None) == parser.get_default(dest):
            setattr(args, dest, value)


def read_run_config(run_dir: str) -> dict:
    """The resolved configs (`RunConfig`, `EnvConfig`, ...) a run wrote to RUN_DIR/config.toml, by section name."""
    from pathlib import Path

    from common.config import SECTIONS, load_toml, resolve

    path = Path(run_dir) / "config.toml"
    if not path.exists():
        raise FileNotFoundError(f"run-dir: no config.toml in {run_dir}")
    data = load_toml(path)
    return resolve([s for s in SECTIONS if s in data], None, data)
