"""Benchmarks: the plant, the whole loop, learning and the paper's controller comparison."""
