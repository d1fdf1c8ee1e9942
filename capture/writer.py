"""The capture stage's names for the recording layer's writer and message builders
(`tdcr.recording.writer`, `tdcr.recording.codecs`): what the daemon writes a session with."""

from tdcr.recording.codecs import (LOG_LEVELS, Encoded, Pieces, calibration_message, color_message,
                                   depth_message, encoded_color_message, encoded_depth_message,
                                   event_message, rotation_to_quaternion, tf_message)
from tdcr.recording.naming import PART_SUFFIX
from tdcr.recording.writer import RecordingWriter, WriterConfig, WriterError

__all__ = ["LOG_LEVELS", "Encoded", "Pieces", "calibration_message", "color_message", "depth_message",
           "encoded_color_message", "encoded_depth_message", "event_message", "rotation_to_quaternion",
           "tf_message", "PART_SUFFIX", "RecordingWriter", "WriterConfig", "WriterError"]
