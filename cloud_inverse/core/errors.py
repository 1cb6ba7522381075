"""Errors with a message meant for the user (CLI one-liner, Blender report)."""


class CloudInverseError(Exception):
    """Bad input or an impossible request; str(e) is a complete one-line reason."""


class Cancelled(CloudInverseError):
    """The user cancelled a running job."""
