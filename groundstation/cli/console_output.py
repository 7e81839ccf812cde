"""The command line's outputs: whether a path can take one, the JSON that must not be lost, stdout
whose reader went away. Shared by every command (groundstation/cli/main.py checks the paths before
anything runs)."""

from __future__ import annotations

import contextlib
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path

OUTPUT_KINDS = {
    "file": "a file, replaced if it exists",
    "log": "a new file: a flight log is never overwritten",
    "dir": "a directory, created if missing (its parent must exist)",
}


def output_path_problem(path: str, kind: str = "file", *, create_parent: bool = False) -> str | None:
    """Why ``path`` cannot take an output of ``kind`` (:data:`OUTPUT_KINDS`), or None.

    ``create_parent``: the directory will be created if missing (the station's own defaults); else
    it must exist. Nothing is created or written here; permissions are checked with ``os.access``
    (which a root user passes: a write can still fail later, and the commands say so then)."""
    if kind not in OUTPUT_KINDS:
        raise ValueError(f"unknown output kind {kind!r}")
    if not path.strip():
        return "is empty: expected a path"
    if "\0" in path:
        return "holds a NUL character: expected a path"
    p = Path(path)
    try:
        if kind == "dir":
            if p.exists() and not p.is_dir():
                return "is a file: expected a directory (one that does not exist yet is created)"
        else:
            if path.endswith(("/", os.sep)) or p.is_dir():
                return "is a directory: expected a file name"
            if kind == "log" and (p.exists() or p.is_symlink()):
                return ("exists: a flight log is never overwritten (give a new file name, or move that "
                        "one away)")
        parent = p.parent
        if create_parent:
            base = parent
            while not base.exists() and base != base.parent:
                base = base.parent
            if not base.is_dir():
                return f"{base} is a file, so the directory {parent} cannot be created"
        else:
            if not parent.exists():
                return (f"the directory {parent} does not exist (create it first: a directory named on "
                        "the command line is never created)")
            if not parent.is_dir():
                return f"{parent} is a file, not a directory"
            base = parent
        if p.exists():
            mode = os.W_OK | os.X_OK if kind == "dir" else os.W_OK
            if not os.access(p, mode):
                return "is not writable (permissions)"
        elif not os.access(base, os.W_OK | os.X_OK):
            return f"cannot create anything in {base} (permissions)"
    except OSError as exc:
        return f"cannot be checked: {exc.strerror or exc}"
    return None


def quiet_stdout() -> None:
    """The reader of stdout went away (``| head``): point stdout at /dev/null so that nothing more
    (not even the interpreter's last flush) raises, as the Python docs' SIGPIPE note does."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):   # no real file descriptor (a test's capture)
        pass


def save_json_output(write: Callable[[], object], data: dict, path: str, flag: str, command: str) -> bool:
    """``write()`` (which writes ``data`` as JSON to ``path``); if that fails, one line naming the
    path and why, then ``data`` as one line of JSON on stderr, so that nothing is lost (module
    docstring). True if it was written."""
    try:
        write()
        return True
    except (OSError, TypeError, ValueError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else f"{type(exc).__name__}: {exc}"
        print(f"groundstation {command}: {flag} {path}: cannot write it ({reason}); the JSON follows here "
              "on stderr instead", file=sys.stderr)
        with contextlib.suppress(OSError, TypeError, ValueError):
            print(json.dumps(data, default=str), file=sys.stderr, flush=True)
        return False
