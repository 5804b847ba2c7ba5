"""The geometry under `semantic_graph.build_graph`: exact Euclidean clustering and the ground plane."""
