"""Fixtures shared by the test folders: faults of the file system (read-only folder, full disk),
and snapshots of a stage's outputs to check that a failure left them whole."""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import pytest


class ReadOnly:
    """Makes folders read-only (``chmod 555``, or as root, whom permissions do not stop,
    ``chattr +i``) and writable again; skips the test where it cannot."""

    def __init__(self) -> None:
        self._undo: dict[Path, Callable[[], object]] = {}

    def __call__(self, folder: Path) -> str:
        """Make ``folder`` read-only; return the problem a write there reports:
        ``permission denied`` (EACCES) or, for an immutable folder, ``operation not permitted``.
        """
        if os.geteuid() == 0:
            if shutil.which("chattr") is None:
                pytest.skip("running as root without chattr: cannot make a folder read-only")
            done = subprocess.run(["chattr", "+i", str(folder)], capture_output=True, check=False)
            if done.returncode != 0:
                pytest.skip(f"cannot make {folder} immutable: {done.stderr.decode().strip()}")
            self._undo[folder] = lambda: subprocess.run(["chattr", "-i", str(folder)], check=True)
        else:
            mode = folder.stat().st_mode
            folder.chmod(0o555)
            self._undo[folder] = lambda: folder.chmod(mode)
        probe = folder / ".probe"
        try:
            probe.touch()
        except OSError as error:
            return str(error.strerror).lower()
        probe.unlink()
        pytest.skip(f"{folder} stays writable here")

    def restore(self, folder: Path | None = None) -> None:
        """Make ``folder`` (default: every folder made read-only) writable again."""
        for key in [folder] if folder is not None else list(self._undo):
            self._undo.pop(key)()


@pytest.fixture
def make_read_only() -> Iterator[ReadOnly]:
    """A :class:`ReadOnly`: call it on a folder; every folder is writable again after the test."""
    read_only = ReadOnly()
    yield read_only
    read_only.restore()


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A folder on a 256 KiB file system (a tmpfs; skips where it cannot be mounted)."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root")
    mount = tmp_path / "small_disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)],
                          capture_output=True, check=False)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs: {done.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=False)


def output_files(root: Path, outputs: Iterable[Path]) -> dict[str, tuple[int, int, bytes]]:
    """Every file of a stage's outputs (files or folders, relative to ``root``): inode,
    modification time and bytes, so a rewrite with the same content still shows."""
    files: list[Path] = []
    for rel in outputs:
        path = root / rel
        files += sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    return {str(p.relative_to(root)): (p.stat().st_ino, p.stat().st_mtime_ns, p.read_bytes())
            for p in files}


def hidden_entries(root: Path) -> list[Path]:
    """Hidden files and folders anywhere under ``root``: staged, temporary or backup copies a
    stage left behind."""
    return sorted(root.rglob(".*"))
