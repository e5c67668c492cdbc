"""Evaluation of trained runs (paper §6): CVaR of success by two independent passes (`cvar`), domination
heatmaps (`dominate`), and the hand-designed test levels (`testsets`), over episodes that run to
completion in parallel (`episodes`), with per-level results cached in each run directory (`results`)."""
