"""Running the tool past one process: the depth stage on a Ray cluster (optional extra)."""
