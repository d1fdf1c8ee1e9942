"""The recording layer: everything that reads or writes a session goes through here.

- `reader`: the one reader (description, messages, frames, raw records), tolerant of files cut
  short and of damaged chunks (`scan`);
- `writer`: sessions (`RecordingWriter`) and sidecars (`SidecarWriter`), on `mcap_writer`, a
  small MCAP writer of our own on the `mcap` library's public records;
- `codecs`: messages <-> numpy (colour, depth, calibration, /tf, quaternions, events);
- `naming`: a session's file names (sidecars, `.part`, recovered copies);
- `recover`: a readable copy of a damaged or truncated recording.
Only modules of this package import `mcap`.
"""

from tdcr.recording.errors import RecordingError, WriterError
from tdcr.recording.naming import PART_SUFFIX, is_sidecar, part_path, recovered_path, sidecar_path
from tdcr.recording.reader import (Message, RawFrame, Recording, check_rig_recording, iter_frames,
                                   iter_messages, iter_records, open_recording, read_info, scan)
from tdcr.recording.scan import Damage

__all__ = ["RecordingError", "WriterError", "PART_SUFFIX", "is_sidecar", "part_path", "recovered_path",
           "sidecar_path", "Message", "RawFrame", "Recording", "check_rig_recording", "iter_frames",
           "iter_messages", "iter_records", "open_recording", "read_info", "scan", "Damage"]
