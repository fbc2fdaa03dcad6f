"""The paper's figures as seeded, reproducible experiments (results JSON + a plot)."""
