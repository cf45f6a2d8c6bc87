"""Errors shared by the commands and the engine, in a module that imports nothing: a camera node or
a router names a bad option without loading the engine's configuration (and with it torch)."""


class ConfigError(ValueError):
    """A configuration that cannot run: the message names the file or option and what was expected."""
