"""Waiting on an event in a test: a file appearing, a process reaching a state, a worker's progress.

Tests never wait a fixed time for something to happen elsewhere (a worker to start, a run to
write its checkpoint): on a loaded machine any fixed time is too short. They wait for the event,
with a limit of minutes that only stops a test that would otherwise hang.
"""

from __future__ import annotations

import time

HANG = 300.0  # seconds: far beyond any wait on a loaded machine, short of a stuck CI job


def wait_for(condition, what: str, timeout: float = HANG, process=None) -> None:
    """Returns once ``condition()`` holds; fails after ``timeout`` s (a hang, not a slow machine).

    ``process`` (a ``subprocess.Popen``): fail at once, with its stderr, if it exits first.
    """
    deadline = time.monotonic() + timeout
    while not condition():
        if process is not None and process.poll() is not None:
            raise AssertionError(
                f"the process exited (code {process.returncode}) before {what}: "
                f"{process.stderr.read().decode() if process.stderr else ''}"
            )
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} did not happen within {timeout:g} s")
        time.sleep(0.05)
