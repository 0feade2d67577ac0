"""Closed-loop evaluation in highway-env: metrics, agents, the runner, result tables."""
