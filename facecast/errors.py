"""Errors a user can cause. Each message says what went wrong and what to do about it.

The CLI prints them as one line and exits non-zero; it never shows a traceback for these.
"""


class FacecastError(Exception):
    """Base of every user-facing error."""


class UsageError(FacecastError):
    """A wrong argument or option value."""


class DataError(FacecastError):
    """A missing, unreadable or malformed input file or dataset."""


class ModelFileError(DataError):
    """A model or profile file that is missing, truncated, tampered, pickled or of another version."""


class RenderError(FacecastError):
    """Off-screen rendering is unavailable (no EGL) or failed."""


class CameraError(FacecastError):
    """A camera that is missing, busy or returns no frames."""


class NetworkError(FacecastError):
    """A zenoh session that cannot be opened or a router that cannot be reached."""
