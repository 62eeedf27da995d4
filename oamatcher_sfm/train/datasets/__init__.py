"""Training datasets: homography pairs, MegaDepth, synthetic and COLMAP pairs."""
