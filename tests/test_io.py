"""Atomic writes and file locks across processes: what is on disk after a writer is killed, and
read-merge-writes by several processes at once."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from pvra_viz.io import TEMP_SUFFIX, atomic_write_text, file_lock, remove_stale_temp_files

CHECKOUT = Path(__file__).resolve().parents[1]  # the package under test, not another install

# Writes ``new`` over the target, but stops for good between the write and the rename (where a
# kill hurts most), after telling the test it got there.
_STUCK_WRITER = r"""
import os, sys, time
from pathlib import Path
import pvra_viz.io as io
target, ready = Path(sys.argv[1]), Path(sys.argv[2])
def stuck_replace(src, dst):
    ready.write_text(src)
    while True:
        time.sleep(60)
io.os.replace = stuck_replace
io.atomic_write_text(target, "new contents")
"""


def _wait_for(path: Path, proc: subprocess.Popen) -> None:
    while not path.exists():
        assert proc.poll() is None, f"the writer exited early with {proc.returncode}"
        time.sleep(0.01)


def temp_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(TEMP_SUFFIX))


def test_a_writer_killed_mid_write_leaves_the_old_file_and_no_temp_file_after_the_next_write(tmp_path):
    folder = tmp_path / "annotations"
    folder.mkdir()
    target = folder / "keypoints.json"
    target.write_text("old contents")
    ready = tmp_path / "ready"
    proc = subprocess.Popen([sys.executable, "-c", _STUCK_WRITER, str(target), str(ready)], cwd=CHECKOUT)
    try:
        _wait_for(ready, proc)
        tmp_name = Path(ready.read_text()).name
        assert temp_files(folder) == [tmp_name]
        # While the writer lives, its temporary file is in use: the clean-up leaves it alone.
        assert remove_stale_temp_files(folder) == []
        assert temp_files(folder) == [tmp_name]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert target.read_text() == "old contents"
    assert temp_files(folder) == [tmp_name]  # what a kill -9 leaves
    # The next start writes into the folder (a draft, a note): the dead writer's file goes.
    atomic_write_text(folder / "other.json", "{}")
    assert temp_files(folder) == []
    assert target.read_text() == "old contents"
    assert (folder / "other.json").read_text() == "{}"


def test_atomic_write_replaces_the_file_and_keeps_its_mode(tmp_path):
    target = tmp_path / "sub" / "report.json"
    atomic_write_text(target, "one")
    target.chmod(0o640)
    atomic_write_text(target, "two")
    assert target.read_text() == "two"
    assert target.stat().st_mode & 0o777 == 0o640
    assert sorted(p.name for p in target.parent.iterdir()) == ["report.json"]


def test_a_user_file_named_like_a_temp_file_is_never_removed(tmp_path):
    (tmp_path / "notes.tmp").write_text("mine")
    (tmp_path / ".notes.tmp").write_text("mine too")
    atomic_write_text(tmp_path / "a.json", "{}")
    assert (tmp_path / "notes.tmp").read_text() == "mine"
    assert (tmp_path / ".notes.tmp").read_text() == "mine too"


_COUNTER = r"""
import sys, time
from pathlib import Path
from pvra_viz.io import atomic_write_text, file_lock
path, n = Path(sys.argv[1]), int(sys.argv[2])
(path.parent / f"ready_{sys.argv[3]}").write_text("")
while not (path.parent / "go").exists():
    time.sleep(0.001)
for _ in range(n):
    with file_lock(path):
        value = int(path.read_text())
        atomic_write_text(path, str(value + 1))
"""


def test_file_lock_makes_read_merge_write_safe_across_processes_and_threads(tmp_path):
    counter = tmp_path / "counter.txt"
    counter.write_text("0")
    n = 100
    procs = [subprocess.Popen([sys.executable, "-c", _COUNTER, str(counter), str(n), who], cwd=CHECKOUT)
             for who in ("a", "b")]

    def bump() -> None:
        for _ in range(n):
            with file_lock(counter):
                value = int(counter.read_text())
                atomic_write_text(counter, str(value + 1))

    threads = [threading.Thread(target=bump) for _ in range(2)]
    try:
        for who, proc in zip(("a", "b"), procs):
            _wait_for(tmp_path / f"ready_{who}", proc)
        (tmp_path / "go").write_text("")
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for proc in procs:
            assert proc.wait(timeout=240) == 0
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
    assert int(counter.read_text()) == 4 * n
    assert (tmp_path / "counter.txt.lock").exists()
    assert temp_files(tmp_path) == []


def test_file_lock_is_held_until_the_block_ends(tmp_path):
    import fcntl

    target = tmp_path / "drafts.json"
    with file_lock(target):
        with open(str(target) + ".lock") as other, pytest.raises(BlockingIOError):
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    with open(str(target) + ".lock") as other:
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)  # free again


def test_the_cache_folder_from_the_environment_expands_the_home_folder(monkeypatch):
    """PVRA_VIZ_CACHE=~/pvc from an env file that does not expand '~': the home's pvc folder, for
    the demo data and the evaluations alike (not a folder named '~' under the working folder)."""
    from pvra_viz.datasets.demo_data import cache_root
    from pvra_viz.io import user_cache_dir

    monkeypatch.setenv("PVRA_VIZ_CACHE", "~/pvc")
    assert user_cache_dir() == Path.home() / "pvc" == cache_root()
    monkeypatch.delenv("PVRA_VIZ_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", "~/xdg")
    assert user_cache_dir() == Path.home() / "xdg" / "pvra-viz" == cache_root()
