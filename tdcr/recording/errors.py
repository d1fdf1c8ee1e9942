"""The recording layer's errors; every message names the file (and the field or byte offset)."""


class RecordingError(Exception):
    """A file that is not a readable rig recording, or a message that does not decode."""


class WriterError(RecordingError, RuntimeError):
    """A recording that cannot be written (path, disk, a message that cannot be encoded)."""
