"""The one resume log of the benchmarks: a run folder's settings and its finished jobs.

A benchmark stores its settings once in ``DIR/bench_config.json`` and appends the record
of every finished job to a JSON-lines log. On a restart on the same DIR it reads the log
and runs only the jobs not in it, so a run killed at any moment resumes without losing or
repeating a finished job.

- :func:`check_settings` / :func:`claim_settings`: a DIR whose stored settings differ from
  the wanted ones (or cannot be read) is refused with a :class:`BadInputError` — a resume
  never mixes two configurations; a new DIR gets the settings written (atomically).
- :meth:`RunLog.append`: one JSON line per record (keys sorted), then flush and fsync, so a
  kill loses at most the line being written.
- :meth:`RunLog.read`: the records in the order written. Appends are whole lines, so only
  the *last* line can be torn by a kill (no newline at its end, or not valid JSON): it is
  dropped and the file truncated to the end of the last complete line, so that the next
  append starts on a line of its own and the complete lines stay byte for byte. A line
  that does not parse anywhere else is not a kill's trace but a damaged log: it is refused
  (BadInputError), never skipped silently.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable

from ..errors import BadInputError
from ..io.atomic import write_json

SETTINGS_NAME = "bench_config.json"


def check_settings(out: Path, settings: dict, what: str) -> dict | None:
    """The stored settings of ``out`` (None when there are none yet); raises when they differ.

    ``settings`` is compared after a JSON round trip (tuples become lists); ``what`` names
    the benchmark in the message ("a planning benchmark").
    """
    path = Path(out) / SETTINGS_NAME
    if not path.exists():
        return None
    try:
        stored = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError):
        stored = None
    if stored != json.loads(json.dumps(settings)):
        raise BadInputError(f"{out}: holds {what} with other settings ({path}); "
                            "use another --out or delete it")
    return stored


def claim_settings(out: Path, settings: dict, what: str) -> None:
    """:func:`check_settings`, then create ``out`` and store ``settings`` there if it has none."""
    if check_settings(out, settings, what) is None:
        Path(out).mkdir(parents=True, exist_ok=True)
        write_json(Path(out) / SETTINGS_NAME, json.loads(json.dumps(settings)))


class RunLog:
    """An append-only JSON-lines log of finished jobs at ``path``."""

    def __init__(self, path):
        self.path = Path(path)

    def read(self) -> list[dict]:
        """The records written so far; a torn last line is dropped (and cut from the file)."""
        if not self.path.exists():
            return []
        data = self.path.read_bytes()
        lines = data.split(b"\n")
        tail = lines.pop()  # b"" when the file ends with a newline, else a line being written
        records = []
        for number, line in enumerate(lines, start=1):
            try:
                records.append(json.loads(line))
            except ValueError:
                if number < len(lines):
                    raise BadInputError(f"{self.path}: line {number} is not a whole record (a damaged log, "
                                        "not a kill's torn last line); use another --out or delete it") from None
                tail = line + b"\n" + tail  # the last line, complete but unreadable: torn too
        if tail:
            with open(self.path, "r+b") as fh:
                fh.truncate(len(data) - len(tail))
                fh.flush()
                os.fsync(fh.fileno())
        return records

    def append(self, records: Iterable[dict]) -> None:
        """Append ``records`` (one line each) and make them durable before returning."""
        text = "".join(json.dumps(r, sort_keys=True) + "\n" for r in records)
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
