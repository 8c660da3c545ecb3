"""Built FMUs (git-ignored build products), the step that builds them, and the runtime wrapper."""
