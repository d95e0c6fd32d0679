"""The one error type the command line turns into a clear message (never a traceback)."""


class BikectlError(Exception):
    """A problem the user can fix: the message names the problem and what to do about it."""
