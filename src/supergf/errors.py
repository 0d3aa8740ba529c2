"""The base of every error supergf raises for bad input; the CLI prints these as one line."""


class SupergfError(Exception):
    """An error caused by the user's input (a file, an option), with a message that says the fix."""
