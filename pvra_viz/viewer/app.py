"""The viser app: one server, shared state (kit, keypoints), one ClientSession per browser tab.

Each browser tab gets its own GUI and its own scene (``client.scene``), so two tabs can look at
different steps or samples. State that must be one truth for everybody (the keypoint
annotations) lives on the app and notifies every session.

The viewer imports kits, datasets, keypoints (and later predictions); nothing imports the
viewer but the command-line entry points.
"""

from __future__ import annotations

import json
import socket
import threading
from pathlib import Path
from typing import Callable, Protocol

import numpy as np
import viser

from pvra_viz.io import atomic_write_text, user_cache_dir
from pvra_viz.kits.catalog import load_kit
from pvra_viz.kits.spec import Kit, KitError

RECENT_FILE = "recent_datasets.json"
RECENT_MAX = 8
REPROJECTION_PIXELS = 1500  # enough for a mean to 0.01 mm, cheap enough for every sample switch
AMBIENT_LIGHT_NAME = "/lights/ambient"  # every tab's fill light, in place of the environment map
AMBIENT_LIGHT_INTENSITY = 0.87  # of white: the faces away from the default lights readable, the tops not washed out


class PortBusyError(RuntimeError):
    pass


class Panel(Protocol):
    """One view of the app. Builds its GUI in a folder and its scene under its own root node."""

    title: str

    def __init__(self, session: "ClientSession") -> None: ...

    def set_active(self, active: bool) -> None: ...

    def on_kit_changed(self) -> None: ...


def check_port_free(host: str, port: int) -> None:
    """Raise PortBusyError if something already listens on host:port.

    viser silently moves to the next free port; a user who typed --port 8080 must not end up
    on a different app or port without being told.
    """
    if port == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as e:
            raise PortBusyError(f"port {port} on {host} is busy ({e.strerror}); choose another one with --port") from None


class ViewerApp:
    """The running app. ``kit`` is the current kit; replace it with :meth:`open_kit`."""

    def __init__(self, kit: Kit, *, host: str = "127.0.0.1", port: int = 8080, data: str | Path | None = None,
                 annotations_root: str | Path = "annotations", token: str | None = None,
                 evaluations_root: str | Path | None = None, evaluation_dir: str | Path | None = None,
                 annotate_data: str | Path | None = None, evaluation_batch: int = 1) -> None:
        """``token``: required of every request (generated when ``host`` is not loopback and none
        is given). ``evaluations_root``: where the Evaluation view writes (default: the user
        cache's evaluations/). ``evaluation_dir``: a folder the Failures view opens first (from
        the command line, so its tags may be saved there). ``annotate_data``: a BOP dataset of
        captures the Annotate view opens and writes into (drafts, scene_gt.json).
        ``evaluation_batch``: samples each method runs on at once in the app's evaluations (the
        start-up one and the Evaluation view's; ``evaluate --batch``)."""
        from pvra_viz.keypoints.store import KeypointStore
        from pvra_viz.viewer.security import RequestGuard, WriteRoots, check_token, is_loopback, new_token

        if int(evaluation_batch) < 1:
            raise ValueError(f"evaluation batch {evaluation_batch}: expected 1 or more samples")
        self.evaluation_batch = int(evaluation_batch)
        self.lock = threading.RLock()
        self.kit = kit
        self.data = data
        self.annotations_root = Path(annotations_root)
        self.keypoints = KeypointStore(self.annotations_root)
        from pvra_viz.annotation.pose_store import PoseStore

        self.poses = PoseStore()  # the poses annotated in captures, shared by every tab
        self.annotate_data = Path(annotate_data) if annotate_data is not None else None
        self.sessions: dict[int, ClientSession] = {}
        self._datasets: dict[tuple, object] = {}
        self._opening: dict[tuple, threading.Lock] = {}
        self._corrupted: dict[tuple, object] = {}  # (dataset id, name, severity, seed) -> its CorruptedDataset
        self._keypoint_cache: dict[tuple[str, str], tuple] = {}
        from pvra_viz.viewer.prediction_methods import MethodRegistry

        self.methods = MethodRegistry()  # loaded checkpoints / plugins / prediction files, shared by every tab
        self.evaluations_root = Path(evaluations_root) if evaluations_root is not None else user_cache_dir() / "evaluations"
        self.evaluation_dir = evaluation_dir
        # What a browser may make the app write into: nothing else (typed paths are checked).
        self.write_roots = WriteRoots([self.annotations_root, self.evaluations_root]
                                      + ([evaluation_dir] if evaluation_dir else [])
                                      + ([self.annotate_data] if self.annotate_data is not None else []))
        if token is None and not is_loopback(host):
            token = new_token()  # beyond this machine nobody gets in without the printed URL
        self.token = check_token(token) if token is not None else None
        self.guard = RequestGuard(host, self.token)
        check_port_free(host, port)
        from pvra_viz.viewer.security import start_guarded_server

        self.server = start_guarded_server(self.guard, host=host, port=port, verbose=False)
        if port != 0 and self.server.get_port() != port:
            real = self.server.get_port()
            self.server.stop()
            raise PortBusyError(f"port {port} on {host} is busy (viser would have used {real}); choose another one with --port")
        self.host = host
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        if self.host in ("0.0.0.0", "::"):
            host = "localhost"
        return f"http://{host}:{self.port}"

    @property
    def open_url(self) -> str:
        """The URL to print: with the token when the app needs one (like Jupyter's)."""
        return self.url + (f"/?token={self.token}" if self.token else "")

    def _on_connect(self, client: viser.ClientHandle) -> None:
        session = ClientSession(self, client)
        with self.lock:
            self.sessions[client.client_id] = session

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self.lock:
            session = self.sessions.pop(client.client_id, None)
        if session is not None:
            session.close()

    def open_kit(self, path: str | Path | None) -> Kit:
        """Load a kit and make it current for every tab. Raises KitError; the old kit stays."""
        kit = load_kit(path)
        with self.lock:
            self.kit = kit
            sessions = list(self.sessions.values())
        for session in sessions:
            try:
                session.kit_changed()
            except Exception as e:  # one tab's view (or a tab closing meanwhile) must not keep the others on the old kit
                print(f"[pvra-viz] a tab could not switch to kit {kit.name}: {type(e).__name__}: {e}", flush=True)
        return kit

    # -- data shared by every tab -----------------------------------------------------------
    def dataset(self, path: str, progress: Callable[[str], None] | None = None):
        """The reader of a dataset folder ('demo' = the built-in demo dataset), opened once and
        shared by every tab. Raises the reader's DatasetError (it says what layout it expected)."""
        from pvra_viz.datasets import detect_layout, open_dataset

        if path == "demo":
            from pvra_viz.datasets.demo_data import demo_dataset_path
            from pvra_viz.kits.demo import demo_kit

            key, kit, folder = ("demo",), None, None
        else:
            folder = Path(path).expanduser().resolve()
            layout, root, _ = detect_layout(folder)
            # 6DAPose datasets carry their kit; a BOP dataset uses its kit.json if it has one, else
            # the app's current kit (parts matched by obj_id).
            kit = None if layout == "6dapose" or (root / "kit.json").is_file() else self.kit
            key = (str(folder), id(kit))
        with self.lock:
            opening = self._opening.setdefault(key, threading.Lock())
        with opening:  # two tabs (or the start-up thread) asking at once open it once
            with self.lock:
                if key in self._datasets:
                    return self._datasets[key]
            if folder is None:
                if progress:
                    progress("Preparing the demo dataset (first use generates it, under a minute)...")
                dataset = open_dataset(demo_dataset_path(progress=True), kit=demo_kit())
            else:
                dataset = open_dataset(folder, kit=kit)
                self._remember_dataset(str(folder))
            with self.lock:
                return self._datasets.setdefault(key, dataset)

    def read_through(self, dataset, corruption: dict | None):
        """``dataset`` read through ``corruption`` ({"name", "severity", "seed"}; None or severity
        0: the dataset itself), one object per (dataset, corruption) shared by every tab (the
        prediction caches are keyed by the dataset object). CorruptionError for a bad one."""
        if dataset is None or not corruption or not int(corruption.get("severity", 0)):
            return dataset
        from pvra_viz.datasets.corrupted import CorruptedDataset

        key = (id(dataset), str(corruption["name"]), int(corruption["severity"]), int(corruption.get("seed", 0)))
        with self.lock:
            found = self._corrupted.get(key)
            if found is None or found.inner is not dataset:
                found = self._corrupted[key] = CorruptedDataset(dataset, key[1], key[2], key[3])
            return found

    def recent_datasets(self) -> list[str]:
        try:
            paths = json.loads((user_cache_dir() / RECENT_FILE).read_text())
            return [p for p in paths if isinstance(p, str)][:RECENT_MAX]
        except (OSError, ValueError):
            return []

    def _remember_dataset(self, path: str) -> None:
        paths = [path] + [p for p in self.recent_datasets() if p != path]
        try:
            atomic_write_text(user_cache_dir() / RECENT_FILE, json.dumps(paths[:RECENT_MAX]))
        except OSError:
            pass  # a read-only cache costs the recent list, nothing else

    def target_keypoints(self, kit: Kit, part: str):
        """The exported keypoints (K, 3) of a part (annotations/<kit>/<part>/farthest*.txt), or None."""
        from pvra_viz.keypoints.files import KeypointFileError, annotation_dir, read_export

        try:
            folder = annotation_dir(self.annotations_root, kit.name, part)
            stamp = max((f.stat().st_mtime_ns for f in folder.glob("farthest*.txt")), default=None)
        except (OSError, ValueError):
            return None
        if stamp is None:
            return None
        key = (kit.name, part)
        cached = self._keypoint_cache.get(key)
        if cached is None or cached[0] != stamp:
            try:
                cached = (stamp, read_export(folder, kit.parts[part]).state.points)
            except (KeypointFileError, OSError, ValueError):
                cached = (stamp, None)
            self._keypoint_cache[key] = cached
        return cached[1]

    def reprojection_summary(self, sample) -> dict[str, float]:
        """Mean ground-truth reprojection error (mm) of the target and base of a sample (check-data's measure)."""
        from pvra_viz.datasets.check import reprojection_errors_m

        step = sample.kit.step(sample.step)
        out = {}
        for name in (step.target, step.base):
            try:
                errors = reprojection_errors_m(sample, name, max_pixels=REPROJECTION_PIXELS)
            except Exception:  # a sanity figure never takes the panel down
                continue
            if len(errors):
                out[name] = float(np.mean(errors) * 1000)
        return out

    def stop(self) -> None:
        self.server.stop()
        self.methods.stop()


class ClientSession:
    """The state of one browser tab: its view selector and one panel per view."""

    def __init__(self, app: ViewerApp, client: viser.ClientHandle) -> None:
        from pvra_viz.viewer.annotate.panel import AnnotatePanel
        from pvra_viz.viewer.assembly.panel import AssemblyPanel
        from pvra_viz.viewer.dataset.panel import DatasetPanel
        from pvra_viz.viewer.evaluation.panel import EvaluationPanel
        from pvra_viz.viewer.failures.panel import FailuresPanel
        from pvra_viz.viewer.framing import CameraPlacer
        from pvra_viz.viewer.keypoints.panel import KeypointPanel

        from pvra_viz.viewer.gui_checks import install as check_gui_values

        self.app = app
        self.client = client
        self.on_disconnect: list[Callable[[], None]] = []
        # Before any element exists: no value a browser sends reaches a handler unchecked.
        check_gui_values(client.gui, lambda reason: self.notify("Value refused", reason, error=True))
        client.scene.set_up_direction("+z")
        # No shadows: they show nothing a pose needs (the parts float in the camera's frame, no
        # floor) and halve the frame rate of a software-rendered browser (bench_viewer.py).
        client.scene.configure_default_lights(enabled=True, cast_shadow=False)
        # No environment map either: with viser's default HDRI a software-rendered tab (a machine
        # without a GPU, the browser tests) spends 2.6x the CPU opening the page (the map's
        # prefiltering), 1.4x per frame and 2x idle (bench/bench_page.py). An ambient light fills
        # in for it: without one, the faces turned away from the two default lights are black.
        client.scene.configure_environment_map(hdri=None)
        client.scene.add_light_ambient(AMBIENT_LIGHT_NAME, color=(255, 255, 255), intensity=AMBIENT_LIGHT_INTENSITY)
        client.gui.configure_theme(control_width="large")
        # Every view moves the tab's camera through this one placer (the last placement wins).
        self.camera_placer = CameraPlacer(client.camera)
        client.camera.on_update(self.camera_placer.reported)
        panel_types: list[type] = [AssemblyPanel, KeypointPanel, DatasetPanel, EvaluationPanel, FailuresPanel,
                                   AnnotatePanel]
        self.view = client.gui.add_dropdown("View", [t.title for t in panel_types], initial_value=panel_types[0].title)
        self.panels: dict[str, Panel] = {}
        for panel_type in panel_types:
            self.panels[panel_type.title] = panel_type(self)
        self._show(self.view.value)

        @self.view.on_update
        def _(_event) -> None:
            self._show(self.view.value)

    def _show(self, title: str) -> None:
        self.client.scene.set_up_direction(getattr(self.panels[title], "up_direction", "+z"))
        for name, panel in self.panels.items():
            if name != title:
                panel.set_active(False)
        self.panels[title].set_active(True)

    def notify(self, title: str, body: str, error: bool = False) -> None:
        self.client.add_notification(title, body, color="red" if error else None,
                                     auto_close_seconds=None if error else 5.0)

    def open_kit(self, path: str) -> None:
        """Open a kit typed in the GUI; a bad kit is a notification, never a crash."""
        try:
            kit = self.app.open_kit(path.strip() or None)
        except KitError as e:
            print(f"[pvra-viz] cannot open kit: {e}", flush=True)
            self.notify("Cannot open kit", str(e), error=True)
            return
        self.notify("Kit opened", f"{kit.name}: {len(kit.parts)} parts, {kit.n_steps} steps")

    def kit_changed(self) -> None:
        for name, panel in self.panels.items():
            try:
                panel.on_kit_changed()
            except Exception as e:  # one view's failure is that view's: the others take the new kit
                print(f"[pvra-viz] the {name} view could not take the new kit: {type(e).__name__}: {e}", flush=True)

    def close(self) -> None:
        for callback in self.on_disconnect:
            callback()
