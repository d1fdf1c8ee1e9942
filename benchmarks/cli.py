"""`tdcr bench NAME [args]`: run benchmarks/NAME.py; `tdcr bench all --json`: every one of them
except the long ones (`paper`: the whole experiment, about an hour; run it by name).

Each benchmark module has `main(argv) -> int` and prints one JSON object. `all` runs each in
its own interpreter (they start threads, ptys and fake devices; one must not disturb the next)
and prints one JSON object keyed by name; a benchmark that fails appears as {"error": ...} and
makes the exit status non-zero.
"""

from __future__ import annotations

import importlib
import json
import os
import pkgutil
import signal
import subprocess
import sys
import time

import benchmarks

_NOT_BENCHMARKS = {"cli"}
_NOT_IN_ALL = {"paper"}      # about an hour on two cores: only when asked for by name


def available() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(benchmarks.__path__)
                  if not m.name.startswith("_") and m.name not in _NOT_BENCHMARKS)


def _usage() -> str:
    return ("usage: tdcr bench NAME [args] | tdcr bench all [--json] [--timeout S]\n"
            f"benchmarks: {', '.join(available()) or '(none)'}\n"
            f"`all` runs every one except {', '.join(sorted(_NOT_IN_ALL))} (long: run it by name).\n"
            "Run `tdcr bench NAME --help` for the options of one.")


def _run_one_isolated(name: str, timeout_s: float) -> dict:
    code = f"import sys, benchmarks.{name} as m; sys.exit(m.main(sys.argv[1:]))"
    t0 = time.perf_counter()
    # own process group: a timed-out benchmark is stopped together with what it started
    proc = subprocess.Popen([sys.executable, "-c", code, "--json"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.communicate()
        return {"error": f"timed out after {timeout_s:g} s"}
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = (stderr or stdout).strip().splitlines()[-3:]
        return {"error": f"exit status {proc.returncode}: {' | '.join(tail)}"}
    lines = [ln for ln in stdout.strip().splitlines() if ln.strip()]
    try:
        out = json.loads(lines[-1])
    except (IndexError, json.JSONDecodeError):
        return {"error": f"did not print a JSON object (stdout: {stdout[-200:]!r})"}
    if isinstance(out, dict):
        out.setdefault("bench_wall_s", round(wall, 1))
    return out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name == "all":
        timeout = 900.0
        if "--timeout" in rest:
            i = rest.index("--timeout")
            try:
                timeout = float(rest[i + 1])
            except (IndexError, ValueError):
                print("tdcr bench all: --timeout needs seconds", file=sys.stderr)
                return 2
        results = {}
        for n in (n for n in available() if n not in _NOT_IN_ALL):
            print(f"tdcr bench: running {n} ...", file=sys.stderr, flush=True)
            results[n] = _run_one_isolated(n, timeout)
        print(json.dumps(results, sort_keys=True))
        return 1 if any(isinstance(v, dict) and "error" in v for v in results.values()) else 0
    if name not in available():
        print(f"tdcr bench: unknown benchmark {name!r}\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"benchmarks.{name}")
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
