"""Multi-view geometry from keypoints: rigid factorization and camera initialisation (paper Sec. 3.2-3.3)."""
