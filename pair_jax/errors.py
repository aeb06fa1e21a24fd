"""The errors a user's input can raise before anything runs (the CLI's exit code 2)."""


class ConfigError(ValueError):
    """An impossible or inconsistent configuration; the message names the field."""
