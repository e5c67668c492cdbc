"""Analyses of trained runs: how well level scores find the learning frontier (score_analysis)."""
