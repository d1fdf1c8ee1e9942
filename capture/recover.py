"""`tdcr recover X.mcap[.part]`: a readable copy of a recording cut short (SIGKILL, power loss)
or damaged, written beside it; the original is never touched.

Every whole record is kept, damaged chunks are skipped (the time ranges they held are printed
and go into the copy's `recovery` metadata), and reading stops where the file does
(tdcr.recording.recover does the work).
"""

from __future__ import annotations

import argparse
import sys

from tdcr.recording.recover import RecoverError, RecoverResult, recover

__all__ = ["RecoverError", "RecoverResult", "recover", "main"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tdcr recover", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", help="a truncated or damaged recording (.mcap or .mcap.part)")
    ap.add_argument("-o", "--output", help="output path (default: <session>.recovered.mcap beside it)")
    ap.add_argument("--force", action="store_true", help="replace an existing output file")
    args = ap.parse_args(argv)
    try:
        # the bar is drawn only on a terminal (tdcr.progress)
        res = recover(args.recording, args.output, force=args.force, progress=True)
    except RecoverError as exc:
        print(f"tdcr recover: {exc}", file=sys.stderr)
        return 1
    lost = res.source_bytes - res.stopped_at
    print(res.path)
    for d in res.lost:
        print(f"tdcr recover: {args.recording}: {d.describe()}", file=sys.stderr)
    print(f"{res.messages} messages in {res.chunks} chunks, {res.attachments} attachments, "
          f"{res.metadata} metadata; {len(res.lost)} damaged ranges skipped; {lost} trailing bytes "
          f"not used ({res.reason})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
