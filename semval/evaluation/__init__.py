"""Evaluation against ground truth and between runs: GT cameras, camera errors, scoring, run comparison."""
