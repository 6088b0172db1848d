"""Prefect flows and tasks: thin wrappers over :mod:`miner_core` (the orchestration issue fills this in)."""
