"""Atomic file output: write to a temporary file beside the target, then rename it into place."""
from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path


def json_number(x):
    """``x`` as a float for JSON, or None where it is nan or infinite (JSON has no such numbers)."""
    x = float(x)
    return x if math.isfinite(x) else None


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _stage(path: Path) -> str:
    """A new empty temporary file beside ``path``, with the permissions a plain ``open(path, "w")`` gives.

    (``mkstemp`` creates files readable only by their owner; the renamed output would keep that mode.)
    """
    directory = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix or ".tmp", dir=directory)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
    finally:
        os.close(fd)
    return tmp


def missing_parents(path) -> list[Path]:
    """The directories above ``path`` that do not exist yet, outermost first."""
    missing = []
    parent = Path(path).absolute().parent
    while not parent.exists():
        missing.append(parent)
        parent = parent.parent
    return missing[::-1]


def commit_outputs(writers, make_parents: bool = True) -> None:
    """Write several files all-or-nothing: ``writers`` is a list of (path, fn(tmp_path)).

    Missing parent directories are created (unless ``make_parents`` is false). Every file is written to a temporary name first; only when all
    succeeded are they renamed into place. On failure the temporary files and the directories this call
    created are removed again.
    """
    staged, created = [], []
    done = False
    try:
        for path, fn in writers:
            path = Path(path)
            for d in missing_parents(path) if make_parents else ():
                d.mkdir()
                created.append(d)
            try:
                tmp = _stage(path)
                staged.append((tmp, path))
                fn(Path(tmp))
            except OSError as e:  # name the output the user asked for, not the temporary file beside it
                raise OSError(e.errno, e.strerror or str(e), str(path)) from e
        for tmp, path in staged:
            os.replace(tmp, path)
        done = True
    finally:
        for tmp, _ in staged:
            if os.path.exists(tmp):
                os.unlink(tmp)
        if not done:
            for d in reversed(created):
                try:
                    d.rmdir()
                except OSError:
                    pass


def write_atomic(path, fn) -> None:
    """Write one file atomically with ``fn(tmp_path)``, creating missing parent directories."""
    commit_outputs([(path, fn)])


class JsonOutput:
    """``to_json``/``write_json_to`` for a result class with a ``summary_dict()`` (JSON-ready values)."""

    def write_json_to(self, path) -> None:
        """Write :meth:`summary_dict` to ``path`` as it is (see :meth:`to_json` for the atomic write)."""
        import json

        Path(path).write_text(json.dumps(self.summary_dict(), indent=2) + "\n")

    def to_json(self, path) -> None:
        """Write :meth:`summary_dict` as JSON (atomically; missing folders are created)."""
        write_atomic(path, self.write_json_to)


class CsvOutput:
    """``to_csv`` for a result class with a ``write_csv_to(path)``."""

    def to_csv(self, path) -> None:
        """Write the table as CSV (atomically; missing folders are created)."""
        write_atomic(path, self.write_csv_to)
