"""The campaign's append-only result store in its output folder.

``campaign.yaml``  the effective campaign config (written once, atomically, before any trial)
``trials.jsonl``   one JSON line per finished trial, appended as a single ``write`` and fsynced
                   before the runner moves on, so a campaign killed at any moment keeps every
                   trial it reported; a torn last line (killed mid-write) is discarded on resume.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import yaml

from peghole.campaign.config import CampaignConfig
from peghole.errors import ConfigError

CONFIG_NAME = "campaign.yaml"
TRIALS_NAME = "trials.jsonl"
# Fields that hold wall-clock measurements: they differ between runs of the same trial.
TIMING_FIELDS = ("timings_s", "resources")


def strip_timing(record: dict) -> dict:
    """The deterministic part of a trial record (what must be equal for the same config and seed)."""
    return {k: v for k, v in record.items() if k not in TIMING_FIELDS}


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class TrialStore:
    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.config_path = self.folder / CONFIG_NAME
        self.trials_path = self.folder / TRIALS_NAME
        self._lock_fd: int | None = None

    # --- one campaign at a time per folder ---

    def _lock(self) -> None:
        """An exclusive lock on the folder for as long as this process runs the campaign (the
        kernel drops it when the process dies, however it dies)."""
        import fcntl

        fd = os.open(self.folder / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise ConfigError(f"{self.folder}: another campaign is running in this folder; wait for it or "
                              "choose another --out") from None
        self._lock_fd = fd

    def close(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    # --- config ---

    def stored_config(self) -> CampaignConfig | None:
        if not self.config_path.is_file():
            return None
        from peghole.config import load_config

        return load_config(self.config_path, CampaignConfig)

    def open(self, cfg: CampaignConfig, resume: bool) -> CampaignConfig:
        """Prepare the folder for ``cfg``; returns the config to run.

        A new campaign needs a folder without trials. ``resume`` continues the stored campaign:
        it refuses a config whose trials would differ (kind, seed, trial config, threads) and
        accepts a new number of trials (extending or shortening the campaign). Holds the folder's
        lock until ``close``.
        """
        if self.folder.is_dir():
            self._lock()
        stored = self.stored_config()
        n_done = len(self.read())
        if stored is not None and resume:
            if stored.identity() != cfg.identity():
                diff = _diff(stored.identity(), cfg.identity())
                raise ConfigError(
                    f"{self.folder}: cannot resume: the config differs from the stored {self.config_path.name} "
                    f"in {', '.join(diff)}; resume with the stored config (leave out --config) or use another --out")
        elif n_done and stored is None:
            raise ConfigError(f"{self.trials_path} has {n_done} trial(s) but no {CONFIG_NAME} to check them against; "
                              "move it away or choose another --out")
        elif n_done:
            raise ConfigError(f"{self.folder} already holds {n_done} trial(s) of a campaign; pass --resume to "
                              "continue it, or choose another --out")
        if self._lock_fd is None:
            self.folder.mkdir(parents=True, exist_ok=True)
            self._lock()
        self._write_config(cfg)
        self._repair_tail()
        return cfg

    def _write_config(self, cfg: CampaignConfig) -> None:
        tmp = self.config_path.with_suffix(".yaml.tmp")
        with open(tmp, "w") as f:
            f.write(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.config_path)
        _fsync_dir(self.folder)

    # --- trials ---

    def read(self) -> list[dict]:
        """Every complete record, in the order written (first record wins for a trial id)."""
        if not self.trials_path.is_file():
            return []
        out, seen = [], set()
        for line in self.trials_path.read_bytes().split(b"\n"):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # torn last line of a campaign killed mid-write
            if rec.get("trial") in seen:
                continue
            seen.add(rec["trial"])
            out.append(rec)
        return out

    def done(self) -> set[int]:
        return {r["trial"] for r in self.read()}

    def _repair_tail(self) -> None:
        """Cut a torn last line so that the next record starts on a line of its own."""
        if not self.trials_path.is_file():
            return
        data = self.trials_path.read_bytes()
        if data and not data.endswith(b"\n"):
            keep = data.rfind(b"\n") + 1
            with open(self.trials_path, "r+b") as f:
                f.truncate(keep)
                f.flush()
                os.fsync(f.fileno())

    def append(self, record: dict[str, Any]) -> None:
        """Append one finished trial durably: one write of one line, then fsync."""
        line = (json.dumps(record, allow_nan=False, separators=(",", ":")) + "\n").encode()
        new = not self.trials_path.exists()
        fd = os.open(self.trials_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            view = memoryview(line)
            while view:  # a regular file takes it in one write; loop only for safety
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        finally:
            os.close(fd)
        if new:
            _fsync_dir(self.folder)


def _diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k} ({va!r} stored, {vb!r} given)")
    return out
