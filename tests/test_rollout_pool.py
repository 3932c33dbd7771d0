"""The local pool's wait for a worker's reply: bounded, but not by a pause of the whole run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from multiprocessing.connection import Listener, Pipe

import pytest

from trainer.her.rollout import await_reply

WAITER = """
import sys
from multiprocessing.connection import Client
from trainer.her.rollout import await_reply
conn = Client(sys.argv[1], authkey=b"test")
conn.send("waiting")
print(await_reply(conn, timeout_s=3.0, slice_s=1.0), flush=True)
"""


def test_a_reply_that_never_comes_ends_the_wait_within_its_timeout():
    mine, other = Pipe()
    t0 = time.monotonic()
    assert not await_reply(mine, timeout_s=0.3, slice_s=0.1)
    assert 0.25 < time.monotonic() - t0 < 2.0
    other.send("late")
    assert await_reply(mine, timeout_s=0.3, slice_s=0.1) and mine.recv() == "late"


@pytest.mark.slow
def test_a_waiter_stopped_longer_than_its_timeout_still_takes_the_reply(tmp_path):
    """SIGSTOP the waiting process for 5 s (its timeout is 3 s), continue it, then reply:
    a single poll(3) would wake with its deadline gone and call the worker dead."""
    address = str(tmp_path / "sock")
    with Listener(address, authkey=b"test") as listener:
        waiter = subprocess.Popen([sys.executable, "-c", WAITER, address],
                                  stdout=subprocess.PIPE, text=True)
        try:
            with listener.accept() as conn:
                assert conn.recv() == "waiting"
                time.sleep(0.3)  # inside its first slice
                os.kill(waiter.pid, signal.SIGSTOP)
                time.sleep(5.0)
                os.kill(waiter.pid, signal.SIGCONT)
                time.sleep(0.3)
                conn.send("reply")
                out, _ = waiter.communicate(timeout=30)
        finally:
            waiter.kill()
    assert out.strip() == "True"
