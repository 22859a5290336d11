"""The log of a training run: timestamped lines appended to <out>/train.log (kept across resumes), and
echoed to stdout when there is no progress bar. `log.close()` closes the file."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable


def open_run_log(out: Path, progress: bool) -> Callable[[str], None]:
    log_file = open(Path(out) / "train.log", "a")

    def log(msg: str) -> None:
        line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}"
        log_file.write(line + "\n")
        log_file.flush()
        if not progress:
            print(line, flush=True)
    log.close = log_file.close
    return log
