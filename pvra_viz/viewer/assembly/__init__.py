"""The Assembly view: a kit's parts at their assembled poses, step by step."""
