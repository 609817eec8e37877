"""Validation of one run: the observation table, per-point votes, the validators, surfaces and
occlusion, the reprojection check, and the one writer of corrected models."""
