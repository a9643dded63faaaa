"""Finding the served objects in a whole frame (``POST /detect``): per-object cell heads over a tiled feature
pass, window proposals, and the pose engine's verification (``detector.py`` reads top to bottom)."""
