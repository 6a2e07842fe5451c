"""Shared fixtures: a simulator process on a free loopback port and a client connected to it."""

import os
import pathlib
import socket
import subprocess
import sys

import pytest

SIM_DIR = pathlib.Path(__file__).resolve().parents[1]
# The package is imported from the source tree, wherever pytest is started from.
sys.path.insert(0, str(SIM_DIR))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_sim(*args):
    """The driver as a child process listening on 127.0.0.1 only; returns (process, endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONPATH=str(SIM_DIR))
    proc = subprocess.Popen([sys.executable, "-m", "flowactor_sim", "--listen", endpoint, *args],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, endpoint


def stop_sim(proc) -> str:
    proc.terminate()
    try:
        _, err = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return err


@pytest.fixture
def sim_factory():
    """Starts simulators and clients; stops them all at the end of the test, printing their logs."""
    from flowactor_sim.client import SimClient

    started = []

    def make(*args):
        proc, endpoint = start_sim(*args)
        client = SimClient([endpoint])
        started.append((proc, client))
        try:
            client.wait_for_sim(timeout=60)
        except TimeoutError:
            proc.kill()
            raise AssertionError(f"the simulator did not come up: {proc.communicate()[1]}") from None
        return proc, client

    yield make
    for proc, client in started:
        client.close()
        err = stop_sim(proc)
        print(err, file=sys.stderr)
