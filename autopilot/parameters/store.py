# store.py - parameters on disk: MAVProxy's "NAME VALUE" text file, written atomically
"""The persisted parameters: one ``NAME VALUE`` per line, ``#`` starts a comment.

The format of MAVProxy's ``param save`` / ``param load`` (a comma may separate the two
fields, as there), so a file saved by MAVProxy loads here and ours loads in MAVProxy.

Only values that differ from the defaults are written: a parameter never set keeps
following its config file (a new Q in controller.toml shows through), and a parameter
set back to its default drops out of the file and follows the file again from then on.

Loading never fails: a missing file is no values; an unreadable file, an unknown name,
a line that does not parse, a value out of range are each skipped with a warning.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Mapping

from autopilot.parameters.table import PARAMS, ParamSpec

__all__ = ["load", "save", "fsync_folder"]


def load(path: Path | str, table: tuple[ParamSpec, ...] = PARAMS,
         ) -> tuple[dict[str, float], list[str]]:
    """(values found in `path`, one warning per line skipped); the last of two lines
    with one name wins."""
    specs = {s.name: s for s in table}
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return {}, []
    except OSError as e:
        return {}, [f"{path}: not read, defaults used ({e})"]
    values: dict[str, float] = {}
    warnings = []
    for line_no, raw in enumerate(data.splitlines(), start=1):
        where = f"{path}:{line_no}"
        try:  # line by line: one bad byte costs that line, not the file
            line = raw.decode("utf-8")
        except UnicodeDecodeError:
            warnings.append(f"{where}: not UTF-8 text, skipped")
            continue
        fields = line.split("#", 1)[0].replace(",", " ").split()
        if not fields:
            continue
        if len(fields) != 2:
            warnings.append(f"{where}: not 'NAME VALUE', skipped")
            continue
        name, text_value = fields
        s = specs.get(name)
        if s is None:
            warnings.append(f"{where}: unknown parameter {name}, skipped")
            continue
        try:
            value = float(text_value)
        except ValueError:
            warnings.append(f"{where}: {name} value {text_value!r} is not a number, skipped")
            continue
        reason = s.check(value)
        if reason:
            warnings.append(f"{where}: {reason}, skipped")
            continue
        values[name] = value
    return values, warnings


def save(path: Path | str, values: Mapping[str, float], defaults: Mapping[str, float]) -> None:
    """Write the values of `values` that differ from `defaults` to `path`, atomically:
    a reader (or a crash) sees the old file or the new one, never a part."""
    lines = ["# quadpilot parameters (MAVProxy 'param load' format: NAME VALUE).",
             "# Only values that differ from the config files' defaults."]
    lines += [f"{name:<16} {float(value)!r}" for name, value in values.items()
              if value != defaults.get(name)]
    _write_atomic(Path(path), "\n".join(lines) + "\n")


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # The temporary file must be in the same folder: os.replace is atomic only there.
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())     # the data is on disk before the name points at it
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    fsync_folder(path.parent)   # the rename is durable only once the entry is on disk


def fsync_folder(folder: Path) -> None:
    """Put `folder`'s entries (a file created or renamed in it) on disk."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
