"""Training datasets: self-supervised homography pairs and MegaDepth pairs."""
