"""Progress bars (tqdm) for the jobs that take more than a few seconds: `collect demo`, `collect random`,
`eval sculpt`, `calibrate`, `sculpt`, `train`. One rule for all of them (`wanted`): a bar only on a terminal,
off with --no-progress. tqdm draws on stderr and the jobs' lines go to stdout, so both must be a terminal:
a log file, CI or a pipe on either gets no bar, where it would only be noise (carriage-return updates), and
the jobs' own one-line reports are printed either way, above the bar. Services (the training loops) cannot
import this: their command passes them `wanted(args)` as their `progress` flag."""
from __future__ import annotations

import sys
import time


def add_progress_arg(parser) -> None:
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar (there is none anyway when the output is not a terminal)")


def on_terminal() -> bool:
    """Whether a bar is seen as a bar: stderr (tqdm's) and stdout (the lines above it) both terminals."""
    return sys.stdout.isatty() and sys.stderr.isatty()


def wanted(args) -> bool:
    return not getattr(args, "no_progress", False) and on_terminal()


class _Silent:
    """What a bar offers, printing lines instead: those given to `write`, and with `every_s` a plain count
    (`desc: n/total after T s`) at most that often, so a long job in a log file still shows it is moving."""

    def __init__(self, total: int | None = None, desc: str = "", every_s: float | None = None):
        self.total, self.desc, self.every_s, self.n = total, desc, every_s, 0
        self._start = self._last = time.monotonic()

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if self.every_s is not None and now - self._last >= self.every_s:
            self._last = now
            of = f"/{self.total}" if self.total is not None else ""
            print(f"{self.desc}: {self.n}{of} after {now - self._start:.0f} s", flush=True)

    def close(self) -> None: ...

    @staticmethod
    def write(line: str, file=None) -> None:
        print(line, file=file or sys.stdout, flush=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def bar(total: int | None, desc: str, enabled: bool, unit: str = "it", every_s: float | None = None):
    """A tqdm bar (or, disabled, a stand-in with the same methods that prints a count every `every_s`
    seconds if given). Print through its `write` (`file=sys.stderr` for an error) so lines land above the
    bar. Its methods are not thread-safe: threads updating one bar hold a lock."""
    if not enabled:
        return _Silent(total, desc, every_s)
    from tqdm import tqdm

    class _Bar(tqdm):
        @staticmethod
        def write(line: str, *a, **kw):  # tqdm.write keeps the bar below the line
            tqdm.write(line, *a, **kw)
    return _Bar(total=total, desc=desc, unit=unit, dynamic_ncols=True, leave=False, file=sys.stderr)
