"""Sensing: object detection on the finger and fixed cameras, two-view triangulation, tracking,
LED synchronisation and proximity from the finger LED, the sensing pipeline and the blending
state s_t it fills. Imports control and the foundation, never a policy or training."""
