"""Placeholder: the Dataset view (being written)."""


class DatasetPanel:
    title = "Dataset"

    def __init__(self, session) -> None:
        self.folder = session.client.gui.add_folder("Dataset")
        with self.folder:
            session.client.gui.add_markdown("The dataset browser is not built yet.")

    def set_active(self, active: bool) -> None:
        self.folder.visible = active

    def on_kit_changed(self) -> None:
        pass
