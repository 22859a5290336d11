"""Progress bars (tqdm) for the jobs that take more than a few seconds: `collect demo`, `eval sculpt`,
`calibrate`, `sculpt`, `train`. Off with --no-progress, and whenever stdout is not a terminal (a log file,
CI, a pipe), where a bar would only be noise; the jobs' own one-line reports are printed either way, above
the bar."""
from __future__ import annotations

import sys


def add_progress_arg(parser) -> None:
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar (there is none anyway when stdout is not a terminal)")


def wanted(args) -> bool:
    return not getattr(args, "no_progress", False) and sys.stdout.isatty()


class _Silent:
    """What a bar offers, doing nothing but printing lines."""

    def update(self, n: int = 1) -> None: ...
    def close(self) -> None: ...

    @staticmethod
    def write(line: str) -> None:
        print(line, flush=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def bar(total: int | None, desc: str, enabled: bool, unit: str = "it"):
    """A tqdm bar (or, disabled, a stand-in with the same methods). Print through its `write` so lines land
    above the bar."""
    if not enabled:
        return _Silent()
    from tqdm import tqdm

    class _Bar(tqdm):
        @staticmethod
        def write(line: str, *a, **kw):  # tqdm.write keeps the bar below the line
            tqdm.write(line, *a, **kw)
    return _Bar(total=total, desc=desc, unit=unit, dynamic_ncols=True, leave=False)
