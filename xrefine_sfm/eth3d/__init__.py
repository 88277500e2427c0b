"""The ETH3D triangulation benchmark: dataset layout, the per-scene protocol, and the aggregated tables."""
