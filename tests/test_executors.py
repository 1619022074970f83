"""The Ray executor's connection: a bounded wait for the cluster's address, ending in one line.

No Ray cluster is needed: an address where nothing listens is a port of this machine that was
bound and let go, and one that answers is a socket this test listens on.
"""

from __future__ import annotations

import socket
import time
from pathlib import Path

import pytest

from offbench.executors import RAY_CONNECT_SECONDS, RayConnectionError, RayExecutor, check_ray_address
from test_cli_errors import free_port


def test_an_address_where_nothing_listens_gives_up_in_one_line_after_the_wait():
    port = free_port()
    started = time.monotonic()
    with pytest.raises(RayConnectionError) as info:
        check_ray_address(f"127.0.0.1:{port}", timeout=1.5)
    waited = time.monotonic() - started
    assert 1.4 < waited < 10, waited  # it retried for the whole wait, then stopped
    message = str(info.value)
    assert f"no Ray cluster answers at 127.0.0.1:{port}" in message and "for 1.5 s" in message
    assert "\n" not in message and isinstance(info.value, ConnectionError)


def test_the_wait_is_30_seconds_unless_the_environment_says_otherwise(monkeypatch):
    assert RAY_CONNECT_SECONDS == 30.0
    monkeypatch.setenv("OFFBENCH_RAY_CONNECT_SECONDS", "0.5")
    with pytest.raises(RayConnectionError, match="for 0.5 s"):
        check_ray_address(f"ray://127.0.0.1:{free_port()}")


def test_an_address_that_answers_passes_at_once():
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        started = time.monotonic()
        check_ray_address(f"127.0.0.1:{server.getsockname()[1]}", timeout=30)
        assert time.monotonic() - started < 5
    check_ray_address(None)
    check_ray_address("auto")  # Ray finds its own cluster and says at once when there is none


@pytest.mark.parametrize("address", ["nowhere", "host:", ":6379", "host:99999", "host:port", "10.0.0.5:-1"])
def test_an_address_of_the_wrong_shape_is_refused(address):
    with pytest.raises(ValueError, match="--address must be auto or HOST:PORT"):
        check_ray_address(address, timeout=1)


def test_the_executor_waits_the_same_way_before_it_starts_ray(monkeypatch, tmp_path):
    ray = pytest.importorskip("ray")
    monkeypatch.setenv("OFFBENCH_RAY_CONNECT_SECONDS", "1")
    executor = RayExecutor(address=f"127.0.0.1:{free_port()}")
    with pytest.raises(RayConnectionError):
        executor.run([], Path(tmp_path), lambda *a: None, resume=True, order=[])
    assert not ray.is_initialized()
