"""Structure from Motion: ingest, features and matching, semantic match gating, seeded mapping runs."""
