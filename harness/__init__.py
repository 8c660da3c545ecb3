"""Orchestration and the user's doors: configuration, sessions, logs, the CLI."""
