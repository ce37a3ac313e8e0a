"""The one exception a command raises for bad input: main prints it as a one-line reason and exits 2."""


class CliError(Exception):
    """Bad input to a command; the text says what was wrong and how to fix it."""
