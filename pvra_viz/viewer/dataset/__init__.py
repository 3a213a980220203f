"""The Dataset view: one sample's points, images, boxes, and every loaded method's predictions."""
