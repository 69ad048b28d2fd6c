"""`python -m benchmarks --list` and `python -m benchmarks NAME [--quick] [--tls]`.

`--tls` (replay_ingest, weights_broadcast): also measure over mutual TLS, side by side with plain TCP.

The last line a run prints is one JSON object: ``{"bench", "value", "baseline", "ratio", "unit", ...}``.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import math
import signal
import sys
from typing import Any

from common.threads import one_blas_thread

one_blas_thread()  # before anything imports numpy, as every coop command does (common/threads.py)

from benchmarks import discover, is_benchmark  # noqa: E402


def _clean(v: Any) -> Any:
    """JSON has no NaN / inf: they become null. numpy scalars become Python numbers."""
    if hasattr(v, "item") and callable(v.item) and not isinstance(v, (list, dict, str)):
        try:
            v = v.item()
        except (TypeError, ValueError):
            pass
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


def result_record(name: str, result: dict) -> dict:
    """The contract's record: bench first, then value, baseline, ratio (value / baseline unless given) and unit."""
    if not isinstance(result, dict) or "value" not in result or "baseline" not in result or "unit" not in result:
        raise ValueError(f"{name}: run() must return a dict with value, baseline and unit, got {result!r}")
    value, baseline = result["value"], result["baseline"]
    ratio = result.get("ratio")
    if ratio is None:
        try:
            ratio = float(value) / float(baseline)
        except (TypeError, ValueError, ZeroDivisionError):
            ratio = None
    extra = {k: v for k, v in result.items() if k not in ("bench", "value", "baseline", "ratio", "unit")}
    return _clean(
        {"bench": name, "value": value, "baseline": baseline, "ratio": ratio, "unit": result["unit"], **extra}
    )


def _find(name: str):
    if not name.startswith("_"):
        try:
            module = importlib.import_module(f"benchmarks.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"benchmarks.{name}":
                raise
        else:
            if is_benchmark(module):
                return module
    found, _ = discover()
    for b in found:
        if b.name == name:
            return b.module
    return None


def _exit_on_sigterm(signum: int, frame: Any) -> None:
    """SIGTERM ends a benchmark as Ctrl-C does, through its `finally` clauses: the processes it started (a `coop
    train`, children) are stopped, not left running."""
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description="Run one coop-rl benchmark.")
    parser.add_argument("name", nargs="?", help="Benchmark to run (see --list).")
    parser.add_argument("--list", action="store_true", help="List the benchmarks and exit.")
    parser.add_argument("--quick", action="store_true", help="A shorter run (under a minute for most benchmarks).")
    parser.add_argument(
        "--tls",
        action="store_true",
        help="Also measure over mutual TLS, side by side with plain TCP (benchmarks with a tls mode: replay_ingest, "
        "weights_broadcast; needs openssl for the test CA).",
    )
    parser.add_argument(
        "--seeds", type=int, nargs="+", default=None,
        help="Seeds to run, for benchmarks that take several (time_to_success: default 1 2 3).",
    )
    parser.add_argument("--env", default=None, help="Environment, for benchmarks that take one (time_to_success).")
    parser.add_argument("--config", default=None, help="A recipe (coop train TOML), for benchmarks that take one.")
    parser.add_argument("--baseline-config", default=None, help="The recipe to compare against, on the same seeds.")
    parser.add_argument("--arms", nargs="+", default=None,
                        help="synergy_ablation: the arms (extrinsic joint constant shuffled surprise true-next).")
    parser.add_argument("--budget", type=int, default=None, help="synergy_ablation: env steps per run.")
    parser.add_argument("--runs", default=None,
                        help="synergy_ablation: summarise the finished runs under this directory, without training.")
    args = parser.parse_args(argv)
    if args.list:
        found, errors = discover()
        width = max((len(b.name) for b in found), default=0)
        for b in found:
            print(f"{b.name:<{width}}  {b.description}")
        for mod, err in errors.items():
            print(f"(benchmarks.{mod} did not import: {err})", file=sys.stderr)
        return 0
    if not args.name:
        parser.error("name a benchmark, or --list")
    module = _find(args.name)
    if module is None:
        parser.error(f"no benchmark named {args.name!r} (see --list)")
    kwargs = {"quick": args.quick}
    if args.tls:
        if "tls" not in inspect.signature(module.run).parameters:
            parser.error(f"{args.name} has no --tls mode")
        kwargs["tls"] = True
    if args.seeds:
        if "seeds" not in inspect.signature(module.run).parameters:
            parser.error(f"{args.name} takes no --seeds")
        kwargs["seeds"] = args.seeds
    for opt in ("env", "config", "baseline_config", "arms", "budget", "runs"):
        if getattr(args, opt) is not None:
            if opt not in inspect.signature(module.run).parameters:
                parser.error(f"{args.name} takes no --{opt.replace('_', '-')}")
            kwargs[opt] = getattr(args, opt)
    result = module.run(**kwargs)
    record = result_record(module.NAME, result)
    sys.stderr.flush()
    sys.stdout.flush()
    print(json.dumps(record, allow_nan=False), flush=True)
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    sys.exit(main())
