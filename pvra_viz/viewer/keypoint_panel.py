"""Placeholder: the Keypoints view (being written)."""


class KeypointPanel:
    title = "Keypoints"

    def __init__(self, session) -> None:
        self.folder = session.client.gui.add_folder("Keypoints")
        with self.folder:
            session.client.gui.add_markdown("The keypoint editor is not built yet.")

    def set_active(self, active: bool) -> None:
        self.folder.visible = active

    def on_kit_changed(self) -> None:
        pass
