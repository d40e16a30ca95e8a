"""Job functions for the queue tests, importable by worker subprocesses (allow-listed as 'tests.helpers.').

State that must survive across attempts (and processes) lives in files named by the kwargs.
"""

import os
import signal
import time
from pathlib import Path


def add(progress, a: int, b: int) -> dict:
    progress("adding", 0.5, f"{a}+{b}")
    return {"sum": a + b}


def wait_for_file(progress, path: str, timeout_s: float = 20.0) -> dict:
    """Report progress, then block until `path` exists, so a test can watch a running job."""
    progress("waiting", 0.25, f"pid {os.getpid()}")
    deadline = time.monotonic() + timeout_s
    while not os.path.exists(path):
        if time.monotonic() > deadline:
            raise TimeoutError(f"{path} never appeared")
        time.sleep(0.05)
    progress("done", 1.0, "")
    return {"waited": True}


def fail_first(progress, counter: str, failures: int) -> dict:
    """Raise on the first `failures` calls, then succeed; `counter` is a file counting calls."""
    path = Path(counter)
    calls = int(path.read_text()) + 1 if path.exists() else 1
    path.write_text(str(calls))
    if calls <= failures:
        raise RuntimeError(f"planned failure {calls}")
    return {"calls": calls}


def hang_first(progress, marker: str) -> dict:
    """First call: write this process' pid to `marker` and hang (the test kills the worker); later calls
    return at once."""
    path = Path(marker)
    if path.exists():
        return {"first_pid": int(path.read_text()), "pid": os.getpid()}
    path.write_text(str(os.getpid()))
    progress("hanging", 0.5, "kill me")
    time.sleep(120)
    return {"hung": True}


def die_first(progress, marker: str) -> dict:
    """First call: SIGKILL the process running it (as the OOM killer would); later calls succeed."""
    path = Path(marker)
    if not path.exists():
        path.write_text(str(os.getpid()))
        progress("dying", 0.5, "")
        os.kill(os.getpid(), signal.SIGKILL)
    return {"survived": True}


def report_forever(progress, seconds: float) -> dict:
    """Report progress every 20 ms for `seconds` (a mapping that never ends, but keeps reporting)."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        progress("working", 0.5, "")
        time.sleep(0.02)
    return {"finished": True}


def silent_sleep(progress, seconds: float) -> dict:
    """Report once, then block without reporting (a hung native call)."""
    progress("sleeping", 0.1, "")
    time.sleep(seconds)
    return {"slept": True}
