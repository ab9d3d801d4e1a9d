"""Evaluation of controllers on recorded traces: runs, tables, plots, benchmarks."""
