"""Scoring: scored-sample masks, detection and isolation counts, events, ROC, per-scenario
summaries and the robustness block over fresh realisations."""
