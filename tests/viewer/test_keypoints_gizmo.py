"""The Keypoints view's gizmo handler runs on viser's event loop: it must never wait for a lock
another thread holds (a refresh waiting for the keypoint store during a long FPS run held the
panel's lock for seconds, and every tab's messages waited with it)."""

from __future__ import annotations

import asyncio
import threading
import types
from concurrent.futures import ThreadPoolExecutor

import numpy as np


def test_a_gizmo_drag_moves_its_sphere_while_another_thread_holds_the_panels_lock(tmp_path):
    from pvra_viz.kits.catalog import load_kit
    from pvra_viz.viewer.app import ViewerApp
    from tests.viewer.headless_tab import headless_tab

    app = ViewerApp(load_kit("demo"), port=0, annotations_root=tmp_path / "ann", evaluations_root=tmp_path / "ev")
    try:
        with headless_tab(app) as session:
            scene = session.panels["Keypoints"].scene3d
            sphere = types.SimpleNamespace(position=np.zeros(3))
            scene.spheres["uid-1"] = sphere
            scene._gizmo_uid = "uid-1"
            held, release = threading.Event(), threading.Event()

            def hold() -> None:
                with scene._lock:
                    held.set()
                    release.wait(120)

            holder = threading.Thread(target=hold, daemon=True)
            holder.start()
            assert held.wait(10)
            try:
                event = types.SimpleNamespace(phase="update", target=types.SimpleNamespace(position=(0.01, 0.02, 0.03)))
                # On a thread of its own, as viser's event loop is (this test's thread may hold a
                # running loop already: a browser test's in the same worker).
                pool = ThreadPoolExecutor(1)
                done = pool.submit(asyncio.run, scene._gizmo_update(event))
                # A liveness check, not a timing: it ends while the lock is still held, or never.
                done.result(timeout=60)
                assert not release.is_set() and holder.is_alive()
                np.testing.assert_allclose(sphere.position, [0.01, 0.02, 0.03])
            finally:
                release.set()
                holder.join(10)
                pool.shutdown(wait=True)
    finally:
        app.stop()
