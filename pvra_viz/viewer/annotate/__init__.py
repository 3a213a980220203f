"""The Annotate view: poses of every part in recorded frames."""
