"""Output paths checked before the work, claimed for one run, and written whole or not at all.

A run folder is claimed with a lock file beside it (``.NAME.lock``, the owner's pid), written into
a staging folder beside it (``.NAME.staging-PID``) and moved into place only when every file is
written, with a ``COMPLETE`` marker inside. So:

* two runs into one folder at once: the second is refused before it starts;
* a folder that holds an earlier run is refused unless ``force`` (then replaced whole: no old
  plot stays beside a new one);
* a run killed while writing leaves no folder that looks complete (only its staging folder,
  removed by the next run that claims the name);
* a read-only place, or a file where the folder should be, is refused before the work.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from peghole.errors import ConfigError

MARKER = "COMPLETE"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class RunFolder:
    """``with RunFolder(path, force) as staging: write into staging`` — see the module doc."""

    def __init__(self, path: str | Path, force: bool = False):
        self.path = Path(path)
        self.force = force
        self.lock = self.path.parent / f".{self.path.name}.lock"
        self.staging = self.path.parent / f".{self.path.name}.staging-{os.getpid()}"
        self._locked = False

    # -- before the work
    def claim(self) -> "RunFolder":
        p = self.path
        if p.exists() and not p.is_dir():
            raise ConfigError(f"--out {p}: a file is in the way (give a folder)")
        if p.is_dir() and any(p.iterdir()) and not self.force:
            what = "a complete run" if (p / MARKER).exists() else "files"
            raise ConfigError(f"--out {p} already holds {what}; pass --force to replace it, or another --out")
        check_writable_place(p, "--out")
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = self._owner()
            if owner is not None and _pid_alive(owner) and owner != os.getpid():
                raise ConfigError(f"--out {p} is being written by another run (pid {owner}); wait for it, or "
                                  "give another --out") from None
            self.lock.unlink(missing_ok=True)  # a dead run's lock
            return self.claim()
        except OSError as e:
            raise ConfigError(f"--out {p}: cannot write there ({e.strerror}); give a writable folder") from None
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        self._locked = True
        for old in p.parent.glob(f".{p.name}.staging-*"):  # a killed run's leftovers
            shutil.rmtree(old, ignore_errors=True)
        try:
            self.staging.mkdir()
        except OSError as e:
            self.release()
            raise ConfigError(f"--out {p}: cannot write there ({e.strerror}); give a writable folder") from None
        return self

    def _owner(self) -> int | None:
        try:
            return int(self.lock.read_text().strip() or "0") or None
        except (OSError, ValueError):
            return None

    # -- after the work
    def commit(self, summary: dict | None = None) -> Path:
        """Mark the staging folder complete and move it into place (replacing an earlier run)."""
        (self.staging / MARKER).write_text(json.dumps(summary or {}, default=str) + "\n")
        old = None
        if self.path.exists():
            old = self.path.parent / f".{self.path.name}.old-{os.getpid()}"
            self.path.rename(old)
        self.staging.rename(self.path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        self.release()
        return self.path

    def abort(self) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)
        self.release()

    def release(self) -> None:
        if self._locked:
            self.lock.unlink(missing_ok=True)
            self._locked = False

    def __enter__(self) -> Path:
        self.claim()
        return self.staging

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def check_output_file(path: Path | None, what: str = "--json") -> None:
    """Refuse, before the work, an output file that cannot be written: a folder in the way, a
    read-only place. ``-`` (stdout) and None pass."""
    if path is None or str(path) == "-":
        return
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{what} {path} is a folder; give a file name, e.g. {path / 'result.json'}")
    check_writable_place(path, what)


def check_writable_place(path: Path, what: str) -> None:
    """The nearest existing ancestor of ``path`` is a writable folder (nothing is created)."""
    anc = Path(path).absolute().parent
    while not anc.exists():
        anc = anc.parent
    if not anc.is_dir():
        raise ConfigError(f"{what} {path}: {anc} is a file, not a folder")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise ConfigError(f"{what} {path}: {anc} is not writable")


def write_text_atomic(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` whole or not at all (a temporary file beside it, renamed)."""
    path = Path(path)
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}"
    tmp.write_text(text)
    os.replace(tmp, path)
    return path
