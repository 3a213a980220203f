"""Placeholder (being written)."""


class KeypointStore:
    def __init__(self, root) -> None:
        self.root = root
