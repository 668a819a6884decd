"""Shared fixtures: a loopback Zenoh router on a free port (one per test or per module), and
fake Robot Raconteur servers with a bridge on them (`fake`, `faulty`: tests/fakes/bridged.py).

    def test_x(zenoh_router):            # ZenohRouter(endpoint, settings)
        with open_session(zenoh_router.settings) as s: ...

Modules whose services are expensive to start use `module_router` (one router for the
module, scope="module"); everything else gets a fresh router per test.
"""

from __future__ import annotations

import contextlib
import os
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import pytest
from fakes.bridged import BridgedRobot, start_fake

from shared.transport import Router, ZenohSettings, free_port

# A test run started in the background by a non-interactive shell (`pytest &`, nohup, some CI
# runners) inherits SIGINT ignored, and Python then never raises KeyboardInterrupt; the tests
# of what Ctrl-C does (in this process and in the children it starts) need the default.
signal.signal(signal.SIGINT, signal.default_int_handler)


@dataclass(frozen=True)
class ZenohRouter:
    endpoint: str  # tcp/127.0.0.1:PORT, what services get as --connect
    settings: ZenohSettings  # client settings for sessions in the test itself


@contextmanager
def loopback_router() -> Iterator[ZenohRouter]:
    """A router on a free loopback port (multicast scouting off), closed on exit."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Router(endpoint):
        yield ZenohRouter(endpoint, ZenohSettings(connect=(endpoint,)))


@pytest.fixture
def zenoh_router() -> Iterator[ZenohRouter]:
    with loopback_router() as router:
        yield router


@pytest.fixture(scope="module")
def module_router() -> Iterator[ZenohRouter]:
    with loopback_router() as router:
        yield router


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """Torch on one thread for the test: 2 OpenMP threads on a busy 2-core machine are many
    times slower than 1 (modules opt in with `pytestmark = usefixtures(...)`)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def fake():
    """start(script, *args) -> url of a tests/fakes/<script> server; `start.procs` are the
    processes; every fake started is stopped at the end."""
    procs = []

    def start(script: str, *args: str) -> str:
        proc, url = start_fake(script, *args)
        procs.append(proc)
        return url

    start.procs = procs
    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


@pytest.fixture
def faulty(fake, tmp_path, zenoh_router):
    """start(script, fake_args, bridge_args) -> a `BridgedRobot` (a fake, a bridge process on
    it, a session watching its states); everything is stopped after."""
    made: list[BridgedRobot] = []

    def start(script, fake_args=(), bridge_args=()) -> BridgedRobot:
        r = BridgedRobot(fake, tmp_path, zenoh_router.endpoint, script, fake_args, bridge_args)
        made.append(r)
        return r

    yield start
    for r in made:
        with contextlib.suppress(Exception):
            os.kill(r.fake.pid, signal.SIGCONT)
        if r.bridge.proc.poll() is None:
            r.bridge.proc.kill()
            r.bridge.proc.wait(10)
        r.close()
