"""The Keypoints view: pick, correct and export each CAD model's keypoints."""
