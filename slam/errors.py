"""User-facing errors: the CLI prints their message on one line and exits non-zero."""


class LoopmapError(Exception):
    """A problem with the user's input or request, explained in one line (no traceback)."""


class InputError(LoopmapError):
    """The input path cannot be read as LiDAR data."""
