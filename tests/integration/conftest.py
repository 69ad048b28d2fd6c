from __future__ import annotations

import contextlib

import pytest

from common.config import ZenohConfig
from common.transport import free_tcp_port, open_session


@pytest.fixture
def zenoh_pair():
    """Two real Zenoh peers on loopback, multicast scouting off, explicit endpoints: (hub, other, endpoint)."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with contextlib.ExitStack() as stack:
        hub = stack.enter_context(open_session(ZenohConfig(mode="peer", listen=[ep])))
        other = stack.enter_context(open_session(ZenohConfig(mode="peer", connect=[ep])))
        yield hub, other, ep


@pytest.fixture(scope="module")
def fetch():
    """(EnvSpec, reward function) of FetchReach-v4, built once per test module."""
    from common.envs import env_spec, make_env, reward_fn

    env = make_env("FetchReach-v4")
    yield env_spec(env), reward_fn(env)
    env.close()
