"""Operator tools: watch a live run (spy), ask for its state (status), check a role is up
(health)."""
