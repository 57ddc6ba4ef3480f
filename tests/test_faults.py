"""Faults a deployment meets, each bounded in time: the server killed and restarted
under its clients, the server frozen (SIGSTOP), a client killed. Clients get typed errors
within their timeout, never a hang, a restarted server refuses the ids of the old one, and
a killed client's sessions are given back."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from typing import Any

import gymnasium as gym
import pytest

import gats_client
from conftest import freeze, start_server, stop_server
from gats_client import errors


def test_kill_and_restart_old_ids_refused_new_sessions_untouched() -> None:
    first = start_server("--no-model", namespace="faults")
    kw: dict[str, Any] = {"endpoint": first.endpoint, "namespace": first.namespace, "timeout": 2.0}
    old = gats_client.RealPongEnv(**kw)
    old.reset(seed=1)
    old.step(0)
    first.proc.send_signal(signal.SIGKILL)
    first.proc.wait(timeout=10)
    t = time.monotonic()
    # At once: its liveliness token went with it (or, before that news arrives, nobody
    # answers at its keys).
    with pytest.raises(errors.ServerGone):
        old.step(0)
    assert time.monotonic() - t < 1.0, "a dead server is reported at once"

    second = start_server("--no-model", namespace="faults", endpoint=first.endpoint)
    try:
        # Envs of one process share one Zenoh session per endpoint; it reconnects by
        # itself within Zenoh's retry period (1 to 4 s).
        deadline = time.monotonic() + 10
        while True:
            try:
                new = gats_client.RealPongEnv(**kw)
                break
            except errors.ServerUnreachable:
                assert time.monotonic() < deadline, "no reconnection to the restarted server"
                time.sleep(0.2)
        new.reset(seed=2)
        assert new.env_id != old.env_id
        # The old session died with the old server (a new server has a new id): it stays
        # gone, and its id never reaches the new server's sessions.
        with pytest.raises(errors.ServerGone):
            old.step(0)
        # Nor does its close (ids are random, not 1, 2, …).
        old.close()
        new.step(0)
        new.close()
    finally:
        stop_server(second)


def test_a_frozen_server_times_out_cleanly_and_recovers() -> None:
    s = start_server("--no-model", namespace="frozen")
    kw: dict[str, Any] = {"endpoint": s.endpoint, "namespace": s.namespace}
    try:
        # Set up with the default timeout (a loaded machine may take a while), then
        # freeze with a short one.
        env = gats_client.RealPongEnv(**kw)
        env.reset(seed=0)
        envs = gym.make_vec("gats/RealPong-v0", num_envs=3, **kw)
        envs.reset(seed=0)
        assert isinstance(envs.unwrapped, gats_client.RealPongVectorEnv)
        env.conn.timeout = envs.unwrapped.conn.timeout = 0.5
        freeze(s)
        try:
            t = time.monotonic()
            with pytest.raises(errors.RequestTimeout):
                env.step(0)
            assert time.monotonic() - t < 1.5
            t = time.monotonic()
            envs.close()  # one close request per sub-env, each bounded by the timeout
            assert time.monotonic() - t < 3 * 0.5 + 1.5
        finally:
            os.kill(s.proc.pid, signal.SIGCONT)
        # Frozen past its 2 s lease the server counts as gone; back, it is the same server
        # with the same sessions, and they step again once its token is seen again.
        deadline = time.monotonic() + 10
        while True:
            try:
                env.step(0)
                break
            except (errors.ServerGone, errors.ServerUnreachable, errors.RequestTimeout):
                assert time.monotonic() < deadline, "the thawed server's session never came back"
                time.sleep(0.1)
        env.close()
    finally:
        stop_server(s)


def test_a_killed_clients_sessions_are_given_back_after_the_grace() -> None:
    s = start_server("--no-model", "--client-grace", "1", namespace="killed")
    kw: dict[str, Any] = {"endpoint": s.endpoint, "namespace": s.namespace}
    child = (
        "import gats_client, sys, time\n"
        f"envs = gats_client.RealPongVectorEnv(num_envs=3, endpoint={s.endpoint!r}, "
        f"namespace={s.namespace!r})\n"
        "envs.reset(seed=1); print('ready', flush=True); time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
    try:
        env = gats_client.RealPongEnv(**kw)
        env.reset(seed=0)
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        assert env.conn.servers()[0]["sessions"] == 4
        # Killed: no close is ever sent. Its sessions used to stay to the idle timeout
        # (300 s), holding places of the server's table.
        proc.kill()
        proc.wait(timeout=10)
        t = time.monotonic()
        while env.conn.servers()[0]["sessions"] != 1:
            assert time.monotonic() - t < 10, "the killed client's sessions were not closed"
            time.sleep(0.1)
        # This client's session is not touched.
        env.step(0)
        env.close()
    finally:
        proc.kill()
        stop_server(s)
