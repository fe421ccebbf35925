"""Evaluation and benchmarks: quality metrics, batch inference, planner benchmarks and reports."""
