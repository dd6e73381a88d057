"""Errors that are the user's to fix: the CLI prints them as one line and exits with 2."""


class UserInputError(Exception):
    """Bad input: the message names the problem and what to do about it."""
