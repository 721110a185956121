"""Accuracy and speed benchmarks (`make bench`): tables of figures, apart from the jobs."""
