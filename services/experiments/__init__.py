"""Experiment tools: sweep runs, plot and report them, replay and evaluate checkpoints."""
