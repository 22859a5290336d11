"""The log of a training run: timestamped lines appended to <out>/train.log (kept across resumes), and
echoed to stdout when there is no progress bar. `log.close()` closes the file. A line a kill cut short is
ended before the first new one."""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable


def open_run_log(out: Path, progress: bool) -> Callable[[str], None]:
    path = Path(out) / "train.log"
    cut = _last_line_cut(path)
    log_file = open(path, "a")
    if cut:   # a killed run's last line stays apart from the resumed run's first
        log_file.write("\n")

    def log(msg: str) -> None:
        line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}"
        log_file.write(line + "\n")
        log_file.flush()
        if not progress:
            print(line, flush=True)
    log.close = log_file.close
    return log


def _last_line_cut(path: Path) -> bool:
    """Whether the file ends without a newline (a run was killed mid-line); False for none or an empty one."""
    try:
        with open(path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            return f.read(1) != b"\n"
    except OSError:   # no file, or an empty one (a seek before its start)
        return False
