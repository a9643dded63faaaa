"""The pose stages after matching: patch correspondences and PnP, the alignment re-crop, the render-and-compare refinement, the calibrated confidence."""
