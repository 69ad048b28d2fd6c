"""The learner's evaluations in a child process, so that they take neither the learner's GIL nor its CPU time.

On a 2-core machine the learner's update loop holds one core; an evaluation in a thread of the same process (a
MuJoCo env stepped from Python, a numpy policy) competes with it for the GIL: FetchReach with 20 evaluation episodes
every 500 env steps cost the learner ~10% of its updates/s and, because a new evaluation is skipped while the last one
runs, pushed evaluations later than their schedule. The child (`python -m learner.eval_worker`) is started first
thing when the learner starts, builds its environment while the learner imports torch (and tells it the EnvSpec, so
the learner builds no environment of its own), and then runs one evaluation per request.

Protocol over the child's stdin / stdout: frames of a 4-byte big-endian length and a msgpack map.
    parent -> child, first:   {"env": id, "options": {...}, "episodes": n}
    parent -> child, then:    {"seed": int, "weights": Weights.encode()}       (one evaluation each)
    child -> parent:          {"ready": true, "spec": EnvSpec's fields} once, then per request {"episodes", "successes", "mean_return",
                              "flag_counts"} or {"error": text}
The child exits at end of input (the learner closed it, or died: its pipe closes with it) and never outlives it; it
ignores SIGINT / SIGTERM / SIGHUP (sent to the learner's whole process group when a run is stopped), so an evaluation
in flight is not cut off mid-episode.
"""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import threading
from typing import Any, BinaryIO

import msgpack

from common.threads import one_blas_thread

_LEN = struct.Struct(">I")
MAX_FRAME = 256 << 20


class EvalWorkerError(RuntimeError):
    """The evaluation child failed (exited, broke its pipe, or reported an error)."""


def write_frame(out: BinaryIO, obj: dict[str, Any]) -> None:
    data = msgpack.packb(obj, use_bin_type=True)
    out.write(_LEN.pack(len(data)) + data)
    out.flush()


def read_frame(inp: BinaryIO) -> dict[str, Any] | None:
    """The next frame, or None at a clean end of input; a truncated or oversized frame raises EvalWorkerError."""
    head = inp.read(_LEN.size)
    if not head:
        return None
    if len(head) < _LEN.size:
        raise EvalWorkerError("truncated frame header")
    (n,) = _LEN.unpack(head)
    if n > MAX_FRAME:
        raise EvalWorkerError(f"frame of {n} bytes exceeds {MAX_FRAME}")
    data = inp.read(n)
    if len(data) < n:
        raise EvalWorkerError(f"truncated frame: {len(data)} of {n} bytes")
    obj = msgpack.unpackb(data, raw=False)
    if not isinstance(obj, dict):
        raise EvalWorkerError("a frame is not a map")
    return obj


class EvalWorker:
    """The parent's handle on one evaluation child. `run` is called from one thread at a time (the learner's
    evaluator thread); it blocks on the pipe, which releases the GIL."""

    def __init__(self, env_id: str, env_options: dict, episodes: int) -> None:
        env = one_blas_thread(dict(os.environ))
        env.setdefault("PYTHONUNBUFFERED", "1")
        # The child's stderr is the learner's: its warnings land in logs/learner.log. Same process group as the
        # learner, so whoever stops the learner's group stops the child too.
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "learner.eval_worker"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env
        )
        self._lock = threading.Lock()
        self._ready = False
        self._spec: dict | None = None
        write_frame(self.proc.stdin, {"env": env_id, "options": env_options, "episodes": int(episodes)})

    def _reply(self) -> dict[str, Any]:
        try:
            got = read_frame(self.proc.stdout)
        except (OSError, ValueError) as e:
            raise EvalWorkerError(f"evaluation child: {e}") from e
        if got is None:
            raise EvalWorkerError(f"evaluation child exited (status {self.proc.poll()})")
        if "error" in got:
            raise EvalWorkerError(f"evaluation child: {got['error']}")
        return got

    def _await_ready(self) -> None:
        if not self._ready:
            got = self._reply()  # {"ready": true, "spec": {...}}: the child built its environment
            self._spec = got.get("spec")
            self._ready = True

    def spec(self):
        """The environment's EnvSpec, as the child's environment reports it (waits for the child to be ready): the
        learner takes it from here instead of building an environment of its own on its start-up path."""
        from common.envs import EnvSpec

        with self._lock:
            self._await_ready()
        if not self._spec:
            raise EvalWorkerError("evaluation child: its environment reported no spec")
        return EnvSpec(**self._spec)

    def run(self, weights, seed: int):
        """One evaluation of `weights` (common.messages.Weights) from episode seed `seed`: an EvalResult."""
        from common.evaluation import EvalResult

        with self._lock:
            try:
                self._await_ready()
                write_frame(self.proc.stdin, {"seed": int(seed), "weights": weights.encode()})
            except (OSError, ValueError) as e:
                raise EvalWorkerError(f"evaluation child: {e}") from e
            got = self._reply()
        return EvalResult(
            int(got["episodes"]), int(got["successes"]), float(got["mean_return"]),
            flag_counts={str(k): int(v) for k, v in (got.get("flag_counts") or {}).items()},
        )

    def close(self, timeout: float = 10.0) -> None:
        try:
            self.proc.stdin.close()  # end of input: the child exits
        except OSError:
            pass
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5.0)
        finally:
            self.proc.stdout.close()


def start_eval_worker(env_id: str, env_options: dict, episodes: int, say=print) -> EvalWorker | None:
    """An EvalWorker, or None (said once) where the child cannot be started: the caller then evaluates in a thread."""
    try:
        return EvalWorker(env_id, env_options, episodes)
    except OSError as e:
        say(f"[learner] cannot start the evaluation process ({e}): evaluating in a thread")
        return None


def serve(inp: BinaryIO, out: BinaryIO) -> int:
    """The child's loop: build the environment named by the first frame, then evaluate each request."""
    from common.envs import make_env
    from common.evaluation import run_episodes
    from common.messages import Weights
    from common.policy import NumpyPolicy

    head = read_frame(inp)
    if head is None:
        return 0
    try:
        env = make_env(str(head["env"]), **dict(head.get("options") or {}))
        episodes = int(head["episodes"])
    except Exception as e:  # noqa: BLE001 -- reported to the parent, which falls back to evaluating itself
        write_frame(out, {"error": f"cannot make {head.get('env')!r}: {type(e).__name__}: {e}"})
        return 1
    import dataclasses

    from common.envs import env_spec

    try:
        spec = dataclasses.asdict(env_spec(env))
    except ValueError:
        spec = None  # no fixed horizon: the learner finds out on its own
    write_frame(out, {"ready": True, "spec": spec})
    try:
        while (req := read_frame(inp)) is not None:
            try:
                res = run_episodes(env, NumpyPolicy(Weights.decode(req["weights"])), episodes, seed=int(req["seed"]))
                write_frame(out, {"episodes": res.episodes, "successes": res.successes,
                                  "mean_return": res.mean_return, "flag_counts": res.flag_counts})
            except BrokenPipeError:
                raise
            except Exception as e:  # noqa: BLE001 -- one failed evaluation is reported, the child goes on
                write_frame(out, {"error": f"{type(e).__name__}: {e}"})
    except BrokenPipeError:
        pass  # the learner went away
    finally:
        env.close()
    return 0


def main() -> int:
    # The learner decides when evaluation stops: a Ctrl-C or the launcher's SIGTERM to the learner's process group
    # would otherwise kill an evaluation mid-episode; the child ends with its input (the learner's exit closes it),
    # and SIGKILL still ends it.
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    # The protocol gets a private copy of stdout; fd 1 becomes stderr, so that whatever a simulator or library
    # prints cannot corrupt a frame.
    proto = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    with proto:
        return serve(sys.stdin.buffer, proto)


if __name__ == "__main__":
    sys.exit(main())
