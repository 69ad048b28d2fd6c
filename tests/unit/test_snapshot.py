"""Replay snapshots: the file format, a service's state through a snapshot and back, and sampling while one is taken."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from common.config import ReplayConfig
from replay_server.service import ReplayService
from replay_server.snapshot import (
    SnapshotError,
    Snapshotter,
    buffer_checksum,
    read_snapshot,
    snapshot_enabled,
    write_snapshot,
)
from tests.conftest import make_episodes, sparse_reward, wait_until


def _service(spec, capacity_episodes=8, **kw):
    cfg = ReplayConfig(capacity=capacity_episodes * spec.horizon, min_size_to_sample=10, samples_per_insert=4.0,
                       samples_per_insert_tolerance=20.0, **kw)
    return ReplayService(spec, cfg, sparse_reward(), seed=3)


def test_file_round_trip_and_damage_is_detected(tmp_path):
    arrays = {"obs": np.arange(60, dtype=np.float32).reshape(2, 5, 6), "achieved_goal": np.ones((2, 5, 3), np.float32),
              "desired_goal": np.zeros((2, 4, 3), np.float32), "actions": np.full((2, 4, 2), 0.5, np.float32)}
    p = tmp_path / "s"
    n = write_snapshot(p, {"inserted": 8, "big": 2**100}, arrays)
    assert n == p.stat().st_size
    meta, back = read_snapshot(p)
    assert meta == {"inserted": 8, "big": 2**100}
    assert all(np.array_equal(arrays[k], back[k]) for k in arrays)
    raw = bytearray(p.read_bytes())
    raw[-40] ^= 0xFF  # a flipped bit in the last array
    p.write_bytes(bytes(raw))
    with pytest.raises(SnapshotError, match="CRC"):
        read_snapshot(p)
    p.write_bytes(bytes(raw[: len(raw) // 2]))
    with pytest.raises(SnapshotError, match="truncated"):
        read_snapshot(p)
    p.write_bytes(b"not a snapshot at all")
    with pytest.raises(SnapshotError, match="magic"):
        read_snapshot(p)


@pytest.mark.parametrize("inserted_episodes", [5, 13], ids=["partial", "wrapped"])
def test_service_state_survives_a_snapshot(tmp_path, tiny_spec, inserted_episodes):
    svc = _service(tiny_spec)
    for i in range(inserted_episodes):
        svc.insert(make_episodes(1, tiny_spec.horizon, seed=i))
    assert svc.sample(4, 2, timeout=0.1) is not None
    svc.rejections.reject("episodes", "actions.range", "a test rejection")  # counted by reason, kept across restore
    before_meta, before = svc.snapshot_state()
    snap = Snapshotter(svc, tmp_path / "buf.snapshot", every_s=60.0, log=lambda _: None)
    r = snap.snapshot_now()
    assert r.episodes == min(8, inserted_episodes) and r.checksum == buffer_checksum(before)

    lines: list[str] = []
    fresh = _service(tiny_spec)
    assert Snapshotter(fresh, tmp_path / "buf.snapshot", 60.0, log=lines.append).restore() == r.episodes
    after_meta, after = fresh.snapshot_state()
    assert buffer_checksum(after) == r.checksum and f"checksum={r.checksum}" in lines[0]
    for k in ("inserted", "samples", "episodes_inserted", "rng", "success", "rejected", "rejections"):
        assert after_meta[k] == before_meta[k], k
    assert fresh.rejections.counts() == {"episodes.actions.range": 1}
    # the rate limiter continues from the restored counters, and sampling draws what the original would have
    assert fresh.status().insert_allowed == svc.status().insert_allowed
    a, b = svc.sample(4, 1, timeout=0.1), fresh.sample(4, 1, timeout=0.1)
    assert np.array_equal(a.goal, b.goal) and np.array_equal(a.obs, b.obs)
    # inserts go on where they were: the oldest episode is overwritten first in both
    svc.insert(make_episodes(1, tiny_spec.horizon, seed=99))
    fresh.insert(make_episodes(1, tiny_spec.horizon, seed=99))
    assert buffer_checksum(svc.snapshot_state()[1]) == buffer_checksum(fresh.snapshot_state()[1])


def test_restore_into_a_smaller_buffer_keeps_the_newest(tmp_path, tiny_spec):
    svc = _service(tiny_spec)
    for i in range(8):
        svc.insert(make_episodes(1, tiny_spec.horizon, seed=i))
    Snapshotter(svc, tmp_path / "s", 60.0, log=lambda _: None).snapshot_now()
    small = _service(tiny_spec, capacity_episodes=3)
    assert Snapshotter(small, tmp_path / "s", 60.0, log=lambda _: None).restore() == 3
    ids = small.snapshot_state()[1]["achieved_goal"][:, 0, 0]
    assert ids.tolist() == [5000.0, 6000.0, 7000.0]  # make_episodes encodes seed * 1000 in the goal


def test_snapshot_of_another_env_is_refused_and_a_damaged_one_set_aside(tmp_path, tiny_spec):
    from common.envs import EnvSpec

    svc = _service(tiny_spec)
    svc.insert(make_episodes(2, tiny_spec.horizon))
    Snapshotter(svc, tmp_path / "s", 60.0, log=lambda _: None).snapshot_now()
    other = _service(EnvSpec(obs_dim=5, goal_dim=3, act_dim=2, horizon=10, max_action=1.0))
    with pytest.raises(ValueError, match="spec.obs_dim"):
        Snapshotter(other, tmp_path / "s", 60.0, log=lambda _: None).restore()
    (tmp_path / "s").write_bytes(b"COOPRB01garbage")
    lines: list[str] = []
    assert Snapshotter(_service(tiny_spec), tmp_path / "s", 60.0, log=lines.append).restore() == 0
    assert (tmp_path / "s.bad").exists() and "unreadable" in lines[0]


def test_sampling_does_not_wait_for_a_snapshot(tiny_spec):
    """A snapshot holds off inserts while it copies; sampling never takes that lock."""
    svc = _service(tiny_spec)
    for i in range(6):
        svc.insert(make_episodes(1, tiny_spec.horizon, seed=i))
    with svc._insert_lock:  # what a snapshot's copy holds
        assert svc.sample(4, 1, timeout=0.5) is not None
        done = threading.Event()
        t = threading.Thread(target=lambda: (svc.insert(make_episodes(1, tiny_spec.horizon)), done.set()))
        t.start()
        assert not done.wait(0.2)  # the insert waits for the copy
    wait_until(done.is_set, what="the insert after the copy")
    t.join()


def test_snapshot_modes():
    assert snapshot_enabled("auto", 200_000, 200_000) and not snapshot_enabled("auto", 5000, 200_000)
    assert snapshot_enabled("on", 10, 200_000) and not snapshot_enabled("off", 10**9, 200_000)


def test_an_empty_buffer_snapshots_and_restores(tmp_path, tiny_spec):
    svc = _service(tiny_spec)
    r = Snapshotter(svc, tmp_path / "s", 60.0, log=lambda _: None).snapshot_now(force=True)
    assert r.episodes == 0
    assert Snapshotter(_service(tiny_spec), tmp_path / "s", 60.0, log=lambda _: None).restore() == 0


def _insert_into(buffer, seed, spec):
    eps = make_episodes(1, spec.horizon, seed=seed)
    buffer.insert(eps.obs, eps.achieved_goal, eps.desired_goal, eps.actions)


@pytest.mark.parametrize("per_chunk", [1, 3], ids=["inserts-behind-the-copy", "inserts-outrun-the-copy"])
def test_a_snapshot_taken_while_inserts_go_on_is_consistent(tiny_spec, monkeypatch, per_chunk):
    """Inserts between the chunks of a snapshot's copy overwrite only episodes already copied, so the copy is the
    state at the snapshot's start; inserts that outrun the copy make it start again holding inserts off."""
    from replay_server.buffer import EpisodeBuffer

    svc = _service(tiny_spec)
    for i in range(11):  # a wrapped ring of 8
        svc.insert(make_episodes(1, tiny_spec.horizon, seed=i))
    at_start = svc.buffer.copy_episodes()
    real, seeds = EpisodeBuffer.copy_range, iter(range(50, 80))

    def copy_then_insert(self, dest, first, a, b):
        real(self, dest, first, a, b)
        for _ in range(per_chunk):  # inserts that arrive before the next chunk
            _insert_into(self, next(seeds), tiny_spec)

    monkeypatch.setattr(EpisodeBuffer, "copy_range", copy_then_insert)
    meta, got = svc.snapshot_state(chunk_episodes=2)
    if per_chunk == 1:
        assert buffer_checksum(got) == buffer_checksum(at_start) and meta["episodes_inserted"] == 11
    else:
        monkeypatch.setattr(EpisodeBuffer, "copy_range", real)
        assert buffer_checksum(got) == buffer_checksum(svc.buffer.copy_episodes())
        assert meta["episodes_inserted"] == svc.buffer.episodes_inserted > 11
