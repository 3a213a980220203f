"""Server memory taken by an upload over the keypoint limit: refused while it arrives, or after.

    .venv/bin/python bench/bench_upload_memory.py [--mib 64] [--budget-s 300] [--wait-s 60]

A zip of ``--mib`` MiB (over MAX_UPLOAD_BYTES) is uploaded through the Keypoints view's *Upload zip*
in headless Chromium (the file is handed to the browser by path, so it never passes through this
process). The app runs in this process; a thread samples its resident memory (VmRSS) every 10 ms
from before the upload until the refusal is shown. Figures (MB above the level before the upload):
- upload_refused_rss_mb: with the app's limit (pvra_viz/viewer/keypoints/upload_limit.py);
- reference: viser's own path (the whole file assembled, then refused by the size check);
  ``ratio`` = ours / reference.

An upload not refused within 4 x ``--wait-s`` seconds, another wait on the browser longer than
``--wait-s``, or a run longer than ``--budget-s`` stops the bench: it prints the figure if both
runs were measured (else the one it has), then a line ``{"stopped": "<why>", ...}``, and exits
with status 3 (bench/_common.py).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._common import (Budget, add_budget_options, chromium, emit, open_page, page_call, run,  # noqa: E402
                           viser_to_stderr)


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _peak_growth(browser, path: Path, guard: bool, tmp: Path, budget: Budget, wait_s: float) -> float:
    import pvra_viz.viewer.keypoints.panel as kp
    from pvra_viz.kits.catalog import load_kit
    from pvra_viz.viewer.app import ViewerApp

    real = kp.limit_upload_size
    kp.limit_upload_size = real if guard else (lambda *a, **k: False)  # the panels are made per tab
    with viser_to_stderr():
        app = ViewerApp(load_kit(None), host="127.0.0.1", port=0, annotations_root=tmp / f"ann{guard}")
    try:
        page, session = open_page(browser, app, budget, wait_s)
        session.view.value = "Keypoints"
        panel = session.panels["Keypoints"]
        time.sleep(1.0)
        base, peak, done = _rss_mb(), [0.0], threading.Event()

        def sample() -> None:
            while not done.is_set():
                peak[0] = max(peak[0], _rss_mb())
                time.sleep(0.01)

        t = threading.Thread(target=sample, daemon=True)
        t.start()
        try:
            # The file is read by the browser and sent in chunks: longer than a frame or a page.
            upload_s = 4 * wait_s
            page_call(budget, f"the browser to take the {path.stat().st_size >> 20} MiB file", upload_s,
                      lambda ms: page.locator('input[type="file"]').set_input_files(str(path), timeout=ms))
            budget.wait_until(lambda: panel.last_error is not None and "too large" in panel.last_error,
                              "the upload's refusal", upload_s)
            time.sleep(0.5)
        finally:
            done.set()
            t.join()
        page.close()
        return peak[0] - base
    finally:
        kp.limit_upload_size = real
        with viser_to_stderr():
            app.stop()


def main() -> int:
    """Peak server memory while an oversized upload is refused, with the app's limit and without."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mib", type=int, default=64)
    add_budget_options(ap)
    args = ap.parse_args()
    budget = Budget(args.budget_s)
    got: dict[str, float] = {}  # filled as measured, so that a bench that stops early still prints it

    def measure() -> None:
        with tempfile.TemporaryDirectory() as d, chromium() as browser:
            tmp = Path(d)
            path = tmp / "huge.zip"
            path.write_bytes(b"PK" + b"\0" * (args.mib * 1024 * 1024))
            got["ours"] = _peak_growth(browser, path, True, tmp, budget, args.wait_s)
            got["reference"] = _peak_growth(browser, path, False, tmp, budget, args.wait_s)

    def report() -> None:
        if "reference" in got:
            ours, ref = got["ours"], got["reference"]
            emit("upload_refused_rss_mb", ours, "MB", digits=1, upload_mib=args.mib, reference=round(ref, 1),
                 ratio=round(ours / ref, 3) if ref > 0 else None)
        elif "ours" in got:
            emit("upload_refused_rss_mb", got["ours"], "MB", digits=1, upload_mib=args.mib, reference=None,
                 note="the reference run did not finish")

    return run("bench_upload_memory", budget, measure, report)


if __name__ == "__main__":
    sys.exit(main())
