"""The Failures view: an evaluation's samples worst first, each one's close-up and details."""
