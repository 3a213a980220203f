"""Server memory taken by an upload over the keypoint limit: refused while it arrives, or after.

    .venv/bin/python bench/bench_upload_memory.py [--mib 64]

A zip of ``--mib`` MiB (over MAX_UPLOAD_BYTES) is uploaded through the Keypoints view's *Upload zip*
in headless Chromium (the file is handed to the browser by path, so it never passes through this
process). The app runs in this process; a thread samples its resident memory (VmRSS) every 10 ms
from before the upload until the refusal is shown. Figures (MB above the level before the upload):
- upload_refused_rss_mb: with the app's limit (pvra_viz/viewer/upload_limit.py);
- reference: viser's own path (the whole file assembled, then refused by the size check);
  ``ratio`` = ours / reference.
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

from bench._common import emit  # noqa: E402


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _peak_growth(browser, path: Path, guard: bool, tmp: Path) -> float:
    import pvra_viz.viewer.keypoint_panel as kp
    from pvra_viz.kits.catalog import load_kit
    from pvra_viz.viewer.app import ViewerApp

    real = kp.limit_upload_size
    kp.limit_upload_size = real if guard else (lambda *a, **k: False)  # the panels are made per tab
    app = ViewerApp(load_kit(None), host="127.0.0.1", port=0, annotations_root=tmp / f"ann{guard}")
    try:
        page = browser.new_page()
        page.goto(f"{app.url}/?fixedDpr=1")
        while not app.sessions:
            time.sleep(0.05)
        session = next(iter(app.sessions.values()))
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
        page.locator('input[type="file"]').set_input_files(str(path), timeout=300_000)
        deadline = time.time() + 300
        while (panel.last_error is None or "too large" not in panel.last_error) and time.time() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        done.set()
        t.join()
        page.close()
        return peak[0] - base
    finally:
        kp.limit_upload_size = real
        app.stop()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mib", type=int, default=64)
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    from tests.browser.conftest import CHROMIUM_ARGS

    with tempfile.TemporaryDirectory() as d, sync_playwright() as p:
        tmp = Path(d)
        path = tmp / "huge.zip"
        path.write_bytes(b"PK" + b"\0" * (args.mib * 1024 * 1024))
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        try:
            ours = _peak_growth(browser, path, True, tmp)
            ref = _peak_growth(browser, path, False, tmp)
        finally:
            browser.close()
    emit("upload_refused_rss_mb", ours, "MB", digits=1, upload_mib=args.mib, reference=round(ref, 1),
         ratio=round(ours / ref, 3) if ref > 0 else None)


if __name__ == "__main__":
    main()
