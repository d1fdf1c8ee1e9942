"""`tdcr bench export --json`: export speed, dataset size per sample, Dataset loading speed.

The inputs are synthetic labelled sessions (`tdcr.recording.synthetic.write_synthetic_session`:
a constant-curvature robot moving through motion cycles, seen by a 640x480 camera, tendon states
at 500 Hz, labels equal to the true marker points), or given recordings (`--recordings`).
The JSON says which inputs were used.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

from tdcr.recording.synthetic import T0_NS, write_synthetic_session

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tdcr bench export", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object (the default output)")
    ap.add_argument("--sessions", type=int, default=2, help="synthetic sessions (one load condition each)")
    ap.add_argument("--cycles", type=int, default=5)
    ap.add_argument("--cycle-s", type=float, default=6.0, help="seconds per motion cycle")
    ap.add_argument("--image-size", type=int, default=256)
    ap.add_argument("--history", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--workers", type=int, default=0, help="DataLoader workers")
    ap.add_argument("--jobs", type=int, default=1, help="export processes (1: the per-core figure)")
    ap.add_argument("--keep", type=Path, help="keep the work directory here")
    ap.add_argument("--split", default="blocked", help="split policy (random for short recordings)")
    ap.add_argument("--recordings", nargs="+", type=Path,
                    help="export these labelled recordings instead of synthetic sessions")
    args = ap.parse_args(argv)

    from training.data import ShapeDataset, make_loader
    from training.export import ExportError, ExportOptions, export_dataset
    from training.splits import SplitPolicy

    work = Path(tempfile.mkdtemp(prefix="bench-export-")) if args.keep is None else args.keep
    work.mkdir(parents=True, exist_ok=True)
    try:
        loads = ["free", "fe1", "fe2", "fe3"]
        t_gen = time.perf_counter()
        if args.recordings:
            paths = list(args.recordings)
            inputs = "given recordings: " + ", ".join(p.name for p in paths)
        else:
            paths = []
            for i in range(args.sessions):
                p = work / f"session{i}.mcap"
                if not p.exists():
                    write_synthetic_session(p, cycles=args.cycles, cycle_s=args.cycle_s, load=loads[i % 4],
                                            seed=i, t0_ns=T0_NS + i * 10**12)
                paths.append(p)
            inputs = ("synthetic sessions (tdcr.recording.synthetic write_synthetic_session, 640x480 jpeg, "
                      "500 Hz encoders, 30 fps)")
        gen_s = time.perf_counter() - t_gen
        out = work / "dataset"
        opts = ExportOptions(history=args.history, image_size=(args.image_size, args.image_size),
                             overwrite=True, progress=False, jobs=args.jobs, split=SplitPolicy(kind=args.split))
        t0 = time.perf_counter()
        try:
            summary = export_dataset(paths, out, opts)
        except ExportError as exc:
            print(f"tdcr bench export: {exc}", file=sys.stderr)
            return 1
        export_s = time.perf_counter() - t0
        n = summary["samples"]

        ds = ShapeDataset(out, "train")
        loader = make_loader(ds, batch_size=args.batch_size, shuffle=True, num_workers=args.workers, seed=0)
        t1 = time.perf_counter()
        seen = 0
        for batch in loader:
            seen += int(batch["target"].shape[0])
        load_s = time.perf_counter() - t1
        result = {
            "inputs": inputs, "sessions": len(paths),
            "samples": n, "image_size": args.image_size, "history": args.history, "jobs": args.jobs,
            "split": args.split,
            "samples_per_s": round(n / export_s, 1),
            "bytes_per_sample": int(summary["bytes"] / max(n, 1)),
            "load_samples_per_s": round(seen / load_s, 1),
            "load_batch_size": args.batch_size, "load_workers": args.workers,
            "export_s": round(export_s, 3), "session_write_s": round(gen_s, 3),
        }
        print(json.dumps(result))
        return 0
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
