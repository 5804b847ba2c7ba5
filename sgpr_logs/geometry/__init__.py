"""Stages of the geometric check (`sgpr_logs.geometry_check` is its API): same-class
correspondences of one query and its matches, RANSAC of a rigid motion over them, least-squares
refinement. One module per stage so each can be read, tested and changed on its own."""
