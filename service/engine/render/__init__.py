"""Meshes and rendering: loading (and archives), the coarse mesh, the renderer, template crops."""
