"""Torch side of posebank: frozen backbones, trainable aggregators, training and ONNX export.

Kept import-free so `posebank eval` and other numpy-only commands work without torch installed.
"""
