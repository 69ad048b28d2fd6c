"""Atomic files, the checkpoint store (cadence, pruning, fallback on resume), RNG states and the version lease."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from common.durable import atomic_write, atomic_write_json, read_json
from learner.checkpoints import (
    Cadence,
    CheckpointError,
    CheckpointStore,
    UnsafeCheckpointError,
    VersionLease,
    load_plain,
    numbered_name,
    restore_rng,
    rng_state,
)
from learner.env_steps import carry_env_steps
from learner.policy_files import weights_from_checkpoint


def _state(updates: int) -> dict:
    return {"agent": {"w": torch.full((3,), float(updates))}, "o_norm": {}, "g_norm": {}, "updates": updates,
            "policy_version": updates // 10, "env_steps": updates * 2, "synergy": {"extra": 1}}


def test_atomic_write_keeps_the_old_file_when_the_writer_fails(tmp_path):
    p = tmp_path / "f.json"
    atomic_write_json(p, {"a": 1})

    def boom(fh):
        fh.write(b"half of a new fi")
        raise RuntimeError("killed mid-write")

    with pytest.raises(RuntimeError):
        atomic_write(p, boom)
    assert read_json(p) == {"a": 1}
    assert [x.name for x in tmp_path.iterdir()] == ["f.json"]  # no temporary file left behind


def test_store_keeps_the_newest_k_and_latest(tmp_path):
    store = CheckpointStore(tmp_path, keep=3)
    for u in range(1, 7):
        store.save(_state(u * 100), env_steps=u * 1000)
    assert [n for n, _ in store.numbered()] == [4000, 5000, 6000]
    state, path = store.load_newest()
    assert path.name == "latest.pt" and state["updates"] == 600
    assert state["synergy"] == {"extra": 1}  # extra keys travel untouched


@pytest.mark.parametrize("damage", ["truncate", "garbage", "missing", "not_a_checkpoint"])
def test_resume_falls_back_to_the_newest_readable_numbered_checkpoint(tmp_path, damage):
    store = CheckpointStore(tmp_path, keep=5)
    store.save(_state(100), env_steps=1000)
    store.save(_state(200), env_steps=2000)
    (tmp_path / numbered_name(2000)).write_bytes(b"")  # the newest numbered one is damaged too
    latest = tmp_path / "latest.pt"
    if damage == "truncate":
        latest.write_bytes(latest.read_bytes()[:1000])
    elif damage == "garbage":
        latest.write_bytes(b"\x00" * 5000)
    elif damage == "missing":
        latest.unlink()
    else:
        torch.save({"something": "else"}, latest)
    lines: list[str] = []
    state, path = store.load_newest(log=lines.append)
    assert path.name == numbered_name(1000) and state["updates"] == 100
    assert any("falling back to" in ln for ln in lines)


def test_no_readable_checkpoint_is_an_error_naming_each_file(tmp_path):
    (tmp_path / "latest.pt").write_bytes(b"nope")
    with pytest.raises(CheckpointError, match="latest.pt"):
        CheckpointStore(tmp_path).load_newest(log=lambda _: None)


def test_cadence_updates_or_seconds_whichever_first():
    c = Cadence(every_updates=100, every_s=30.0)
    c.reset(0, 1000.0)
    assert not c.due(99, 1029.0)
    assert c.due(100, 1001.0) and c.due(5, 1030.0)
    c.reset(100, 1001.0)
    assert not c.due(150, 1002.0)


def test_rng_states_round_trip():
    state = rng_state()
    a = (torch.rand(3), np.random.rand(3), random.random())
    restore_rng(state)
    b = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]


def test_rng_states_and_numpy_values_load_with_weights_only(tmp_path):
    store = CheckpointStore(tmp_path)
    state = {**_state(100), "rng": rng_state(), "o_norm": {"sum": np.arange(3.0), "count": np.int64(4)}}
    a = (torch.rand(3), np.random.rand(3), random.random())
    store.save(state, env_steps=1000)
    back = torch.load(tmp_path / "latest.pt", weights_only=True)  # no numpy object anywhere in the file
    assert isinstance(back["rng"]["numpy"]["keys"], list) and back["o_norm"]["count"] == 4
    assert back["o_norm"]["sum"].dtype == torch.float64
    restore_rng(back["rng"])
    b = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]


class _Payload:  # anything beyond tensors and plain values: a pickled object could run code when loaded
    def __reduce__(self):
        return (print, ("this ran at load time",))


@pytest.mark.parametrize("hostile", [_Payload(), np.zeros(3)])
def test_a_file_that_needs_more_than_weights_only_is_refused_naming_it(tmp_path, hostile, capsys):
    store = CheckpointStore(tmp_path)
    store.save(_state(100), env_steps=1000)
    latest = tmp_path / "latest.pt"
    torch.save({**_state(200), "extra": hostile}, latest)
    with pytest.raises(UnsafeCheckpointError, match=r"latest\.pt.*weights_only=True"):
        load_plain(latest)
    with pytest.raises(CheckpointError, match=r"latest\.pt.*refused"):
        weights_from_checkpoint(latest)  # `coop eval --checkpoint`
    lines: list[str] = []
    state, path = store.load_newest(log=lines.append)  # resume: the refused file is skipped, saying why
    assert path.name == numbered_name(1000) and any("weights_only" in ln for ln in lines)
    assert "this ran at load time" not in capsys.readouterr().out


def test_version_lease_keeps_a_successor_above_every_published_version(tmp_path):
    lease = VersionLease(tmp_path / "v.lease", block=10)
    for v in range(1, 26):  # published versions 1..25; the checkpoint of the dead learner said 12
        lease.reserve(v)
    successor = VersionLease(tmp_path / "v.lease", block=10)
    assert successor.granted >= 25
    assert max(12, successor.granted) + 1 > 25


def test_env_steps_carry_over_a_restarted_replay_server():
    # the replay server counted 5000 when it died; its successor restored a snapshot at 4200
    offset, seen = carry_env_steps(0, 5000, 4200, new_server=True)
    assert (offset, seen) == (800, 4200) and offset + seen == 5000
    # an older status overtaken by a newer one from the same server changes nothing
    assert carry_env_steps(800, 4300, 4250, new_server=False) == (800, 4300)
    # a server that restored more than was seen (the learner lagged) simply counts on
    assert carry_env_steps(0, 5000, 5100, new_server=True) == (0, 5100)
    # a resumed run whose replay server starts empty (no snapshot): the checkpoint's count carries on
    assert sum(carry_env_steps(0, 3000, 0, new_server=True)) == 3000
