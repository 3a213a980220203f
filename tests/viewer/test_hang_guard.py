"""The test suite's guard against hanging silently: a test stuck on a deadlock fails, with the
stack of every thread, under the limit set in pyproject.toml (pytest-timeout, thread method)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

STUCK_TEST = '''
import threading

def test_waits_for_a_thread_that_waits_for_it():
    lock = threading.Lock()
    lock.acquire()
    helper = threading.Thread(target=lock.acquire, name="stuck-helper-thread", daemon=True)
    helper.start()
    helper.join()  # never returns: the helper waits for the lock this test holds
'''


def test_a_deadlocked_test_fails_with_every_threads_stack(tmp_path):
    (tmp_path / "test_stuck.py").write_text(STUCK_TEST)
    # The project's own pytest settings, with the limit shortened for this test.
    proc = subprocess.run([sys.executable, "-m", "pytest", "-c", str(ROOT / "pyproject.toml"), "--rootdir", str(tmp_path),
                           "-p", "no:cacheprovider", "-o", "timeout=5", str(tmp_path / "test_stuck.py")],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0
    assert "Timeout" in out
    assert "stuck-helper-thread" in out  # the other thread's stack is printed too
    assert "helper.join()" in out  # and the test's own
