"""Bundle-adjusting occupancy reconstruction from silhouettes (paper Sec. 3.3)."""
