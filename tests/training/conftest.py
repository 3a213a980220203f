"""The trainer's tests train the network tests' tiny model on their small generated dataset."""

from tests.models.conftest import demo_keypoints, demo_small, demo_small_dataset  # noqa: F401  (pytest finds a conftest's fixtures only below it)
