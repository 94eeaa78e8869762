"""Robustness: a generated bad-input corpus, property tests and a seeded fuzz run (issue 8)."""
