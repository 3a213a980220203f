"""Run every bench/bench_*.py script; each prints one JSON line per figure.

    .venv/bin/python bench/run_all.py [--timeout-s 900]

A script that stops early (exit status 3, its last line ``{"stopped": ...}``) or fails does not
end the run: the next one starts. A script still running after ``--timeout-s`` (one blocked
outside the waits its own budget bounds) is killed, with a ``{"stopped": ...}`` line for it.
Exits 1 if any script stopped, failed or was killed.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    """Run the bench scripts one after another, whatever the previous one did."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timeout-s", type=float, default=900.0,
                        help="kill a script still running after this long (its own budget is 300 s)")
    args = parser.parse_args()
    not_ok = []
    for script in sorted(HERE.glob("bench_*.py")):
        print(f"# {script.name}", flush=True)
        status = _run(script, args.timeout_s)
        if status != 0:
            not_ok.append(script.name)
            if status is not None:
                print(f"# {script.name}: exit status {status}", flush=True)
    if not_ok:
        print(f"# not finished: {', '.join(not_ok)}", flush=True)
    return 1 if not_ok else 0


def _run(script: Path, timeout_s: float) -> int | None:
    """The script's exit status, or None when it was killed after timeout_s. It runs in a process group of its
    own, so that killing it also ends the browser and playwright's driver it started."""
    proc = subprocess.Popen([sys.executable, str(script)], start_new_session=True)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        print(json.dumps({"stopped": f"killed after {timeout_s:g} s", "bench": script.stem}), flush=True)
        return None
    finally:
        if proc.poll() is None:  # timed out, or Ctrl-C here (its own session does not get the terminal's)
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


if __name__ == "__main__":
    sys.exit(main())
