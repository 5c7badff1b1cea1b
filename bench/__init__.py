"""Benchmarks: scripts that print their figures and save them as JSON under bench/results/."""
