"""Shared fixtures: an isolated ROS domain per test run, and real child processes that are always reaped."""

from __future__ import annotations

import os
import pathlib
import random
import re
import shutil
import signal
import subprocess
import sys
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"

try:
    import hirobot_msgs.msg  # noqa: F401
    import hirobot_common  # noqa: F401
except ImportError:
    pytest.exit("the hirobot workspace is not built/sourced: run `bash scripts/test` (or source scripts/env.bash)",
                returncode=4)

# One DDS domain per run, loopback only: tests never see another graph on this machine, nor the network.
os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(1, 100)))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ["PYTHONUNBUFFERED"] = "1"
HIROBOT = shutil.which("hirobot") or str(ROOT / ".venv" / "bin" / "hirobot")


class Proc:
    """A child process whose combined output goes to a log file the test can wait on."""

    def __init__(self, cmd: list[str], log: pathlib.Path, **kw):
        self.cmd = cmd
        self.log = log
        self._fh = open(log, "wb")
        self.popen = subprocess.Popen(cmd, stdout=self._fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      start_new_session=True, **kw)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for(self, pattern: str, timeout: float = 20.0) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = re.search(pattern, self.text())
            if m:
                return m
            if self.popen.poll() is not None:
                m = re.search(pattern, self.text())
                if m:
                    return m
                raise AssertionError(f"{self.cmd[0]} exited ({self.popen.returncode}) before printing "
                                     f"{pattern!r}:\n{self.text()[-3000:]}")
            time.sleep(0.05)
        raise AssertionError(f"timed out waiting for {pattern!r} from {' '.join(self.cmd)}:\n{self.text()[-3000:]}")

    def signal(self, sig=signal.SIGINT) -> None:
        if self.popen.poll() is None:
            os.kill(self.popen.pid, sig)

    def wait(self, timeout: float = 20.0) -> int:
        return self.popen.wait(timeout=timeout)

    def stop(self, timeout: float = 20.0) -> int:
        """Ctrl-C and wait: a node that shuts down cleanly leaves the ROS graph at once, while a killed
        one's endpoints may linger (the likely cause of a node started after it missing its command)."""
        self.signal(signal.SIGINT)
        try:
            return self.wait(timeout)
        finally:
            self.kill()

    def kill(self) -> None:
        if self.popen.poll() is None:
            try:
                os.killpg(self.popen.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.popen.wait()
        self._fh.close()


@pytest.fixture
def spawn(tmp_path):
    """spawn(cmd, name) starts a process; every one still running is killed at the end of the test."""
    procs: list[Proc] = []

    def start(cmd: list[str], name: str | None = None, **kw) -> Proc:
        name = name or pathlib.Path(cmd[0]).name
        proc = Proc([str(c) for c in cmd], tmp_path / f"{name}-{len(procs)}.log", **kw)
        procs.append(proc)
        return proc

    yield start
    for proc in procs:
        proc.kill()


def peer(*args) -> list[str]:
    """Command line of the test peer process (tests/peer.py)."""
    return [sys.executable, str(TESTS / "peer.py"), *args]


def hirobot(*args) -> list[str]:
    return [HIROBOT, *map(str, args)]


def run_hirobot(*args, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(hirobot(*args), capture_output=True, text=True, timeout=timeout)
