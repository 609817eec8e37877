"""Registration of a run: a per-image verdict from the match graph (folds), and a repaired run."""
