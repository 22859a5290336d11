"""`python -m benchmarks [NAMES...]` (what `make bench` runs): run each benchmarks/bench_*.py as its own
process, one after another, and write their Markdown sections to BENCHMARKS.md under a header naming the
command, the date and the machine.

NAMES select modules ("bus" or "bench_bus"); with NAMES, the other sections already in the output file are
kept, so one benchmark can be re-measured alone. A module that fails (non-zero exit, or a timeout) gets a
FAILED section with the end of its stderr, and the command exits non-zero after running the rest. The file
is rewritten after each module; Ctrl-C or SIGTERM stops the running module and keeps what finished.
"""
from __future__ import annotations

import argparse
import os
import platform
import re
import shlex
import signal
import subprocess
import sys
import time
from datetime import datetime, timezone

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
BEGIN, END = "<!-- begin {} -->", "<!-- end {} -->"


def available() -> list[str]:
    return sorted(f[:-3] for f in os.listdir(HERE) if re.fullmatch(r"bench_\w+\.py", f))


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def header(argv: list[str]) -> str:
    cmd = shlex.join(["python", "-m", "benchmarks", *argv])
    return "\n".join([
        "# SculptBot benchmarks", "",
        f"Last written by `{cmd}` (`make bench` runs them all) on {datetime.now(timezone.utc):%Y-%m-%d %H:%M UTC}"
        + ("; the other sections are kept from earlier runs on this machine." if argv else "."), "",
        f"Machine: {platform.node()}, {os.cpu_count()} CPUs (nproc), {cpu_model()}, "
        f"{platform.system()} {platform.release()}, Python {platform.python_version()}.",
        "Each section is one `benchmarks/bench_*.py`, run as its own process; each compares against a baseline "
        "measured in the same run.", ""])


def run_one(name: str, timeout: float) -> tuple[bool, str, float]:
    """(ok, Markdown section, seconds). The module is killed on a timeout or when we are interrupted."""
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", f"benchmarks.{name}"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        return False, failed(name, f"timed out after {timeout:.0f} s", err), time.monotonic() - t0
    finally:
        if proc.poll() is None:  # KeyboardInterrupt / SIGTERM: leave no benchmark running behind us
            proc.kill()
            proc.wait()
    sys.stderr.write(err)
    if proc.returncode != 0:
        return False, failed(name, f"exit code {proc.returncode}", err), time.monotonic() - t0
    # Taichi prints its banner to stdout when a module starts the clay simulation: not part of the section.
    out = "\n".join(line for line in out.splitlines() if not line.startswith("[Taichi] "))
    return True, out.strip() + "\n", time.monotonic() - t0


def failed(name: str, why: str, stderr: str) -> str:
    tail = "\n".join(stderr.strip().splitlines()[-30:])
    return f"## {name}: FAILED ({why})\n" + (f"\n```\n{tail}\n```\n" if tail else "")


def existing_sections(path: str) -> dict[str, str]:
    try:
        with open(path) as f:
            text = f.read()
    except OSError:
        return {}
    pattern = re.compile(r"<!-- begin (\w+) -->\n(.*?)<!-- end \1 -->", re.S)
    return {m.group(1): m.group(2) for m in pattern.finditer(text)}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    p.add_argument("names", nargs="*", help=f"benchmarks to run (default all: {', '.join(available())})")
    p.add_argument("--output", default=os.path.join(ROOT, "BENCHMARKS.md"))
    p.add_argument("--timeout", type=float, default=1800, help="seconds per benchmark module")
    args = p.parse_args(argv)
    names = [n if n.startswith("bench_") else f"bench_{n}" for n in args.names] or available()
    unknown = [n for n in names if n not in available()]
    if unknown:
        p.error(f"no such benchmark {unknown}; available: {available()}")

    sections = existing_sections(args.output) if args.names else {}
    failures: list[str] = []
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM like Ctrl-C: stop the module, write
    try:
        for name in names:
            print(f"running {name} ...", file=sys.stderr, flush=True)
            ok, text, seconds = run_one(name, args.timeout)
            print(f"{name}: {'ok' if ok else 'FAILED'} in {seconds:.0f} s", file=sys.stderr, flush=True)
            sections[name] = text
            if not ok:
                failures.append(name)
            write(args.output, argv, sections)  # after each module: an interrupted run keeps its results
    except KeyboardInterrupt:
        sections[name] = failed(name, "interrupted", "")
        write(args.output, argv, sections)
        print(f"interrupted; wrote {args.output}", file=sys.stderr)
        return 130
    print(f"wrote {args.output}" + (f"; failed: {', '.join(failures)}" if failures else ""), file=sys.stderr)
    return 1 if failures else 0


def write(path: str, argv: list[str], sections: dict[str, str]) -> None:
    body = [header(argv)]
    failures = [n for n in sorted(sections) if sections[n].startswith(f"## {n}: FAILED")]
    for name in sorted(sections):
        body += [BEGIN.format(name), sections[name].rstrip("\n") + "\n", END.format(name), ""]
    if failures:
        body.append(f"**Failed: {', '.join(failures)}.**\n")
    with open(path, "w") as f:
        f.write("\n".join(body))


if __name__ == "__main__":
    sys.exit(main())
