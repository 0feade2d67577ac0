"""The base of wmgen's user-facing errors: the CLI prints them as one line, exit code 2."""


class WmgenError(Exception):
    """A problem the user can fix; the message names the file/field and the fix."""
