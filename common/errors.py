"""Exceptions shared by the cores and the services."""


class UserError(Exception):
    """A problem the user can fix (bad file, bad argument, bad config).

    The command-line entry point prints it as one line, ``ibvs CMD: error: MESSAGE``, and exits
    with status 2; no traceback. The message says what is wrong and how to fix it.
    """


class ConfigError(UserError, ValueError):
    """A cell configuration value is missing or out of range; the message names the key."""
