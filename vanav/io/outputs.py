"""Where vanav may write: checked before any work, so that nothing a user wrote is lost.

vanav never deletes or overwrites what it did not write. It knows what it wrote from a small
manifest, ``.vanav-outputs``, in each folder it writes into (one name a line: the files and
folders it created there). A dataset directory or a bag is replaced only when the caller asks for
it (``overwrite=True``, ``--force``) and the manifest beside it names it; an output folder
(``run -o``, ``compare -o``) may exist and hold anything, but a file in it that vanav would write
must be absent or named in its manifest (a ``trajectory.csv`` vanav wrote before manifests existed
is recognised by its header). Every refusal is an :class:`InputError` with one line naming the
path, raised before the work starts.
"""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

from vanav.errors import InputError
from vanav.io.atomic import atomic_write
from vanav.streams import STREAMS, TRAJECTORY_COLUMNS

__all__ = ["DATASET_ENTRIES", "MANIFEST", "claim_dataset_dir", "claim_bag", "claim_output_dir", "record_outputs",
           "written_by_vanav", "is_bag_layout", "regular_file"]

#: the manifest of what vanav wrote in a folder
MANIFEST = ".vanav-outputs"

#: what may stand in a vanav dataset directory: its streams, its suite, the folders vanav
#: writes beside them (rendered camera frames, the demo's comparison) and a manifest
DATASET_ENTRIES = frozenset({spec.filename for spec in STREAMS.values()} | {"suite.toml", "images", "comparison", MANIFEST})

#: the files of a ROS2 bag folder as rosbags writes it (sqlite3 or MCAP storage)
_BAG2_SUFFIXES = (".db3", ".mcap", ".db3-shm", ".db3-wal")


def _refuse(path: Path, what: str, force_hint: str) -> InputError:
    return InputError(f"{path}: {what}; vanav does not overwrite it (choose another path{force_hint})")


def claim_file(path: str | os.PathLike, overwrite: bool = False, replaces: str = "what vanav wrote",
               hint: str = "--force") -> Path:
    """Check that one output file may be written at ``path``: a new path, or (``overwrite``) a
    file vanav wrote there (``replaces`` names it in the refusal)."""
    path = Path(path)
    if os.path.lexists(path) and not (overwrite and written_by_vanav(path.parent, path.name)):
        raise _refuse(path, "exists", "" if overwrite else f", or {hint} to replace {replaces}")
    return path


def claim_dataset_dir(path: str | os.PathLike, overwrite: bool = False, hint: str = "--force") -> Path:
    """Check that a dataset directory may be written at ``path``: a new path, or (``overwrite``) a
    vanav dataset directory, which holds only :data:`DATASET_ENTRIES`."""
    path = Path(path)
    if not os.path.lexists(path):
        check_parent(path)
        return path
    if not path.is_dir():
        raise _refuse(path, "exists and is not a dataset directory", "")
    if not overwrite:
        raise _refuse(path, "exists", f", or {hint} to replace a vanav dataset")
    if not written_by_vanav(path.parent, path.name):
        raise _refuse(path, "is not a dataset vanav wrote", "")
    foreign = sorted(e.name for e in path.iterdir() if e.name not in DATASET_ENTRIES)
    if foreign:
        raise _refuse(path, f"holds {foreign[0]!r}, which vanav did not write", "")
    return path


def is_bag_layout(path: Path) -> bool:
    """A ROS1 ``.bag`` / bare ``.mcap`` / ``.db3`` file, or a ROS2 bag folder holding only its
    ``metadata.yaml`` and storage files."""
    if path.is_file():
        return path.suffix.lower() in (".bag", ".mcap", ".db3")
    if path.is_dir():
        names = [e.name for e in path.iterdir()]
        return "metadata.yaml" in names and all(n == "metadata.yaml" or n.endswith(_BAG2_SUFFIXES) for n in names)
    return False


def claim_bag(path: str | os.PathLike, overwrite: bool = False, hint: str = "--force") -> Path:
    """Check that a bag may be written at ``path``: a new path, or (``overwrite``) a bag."""
    path = Path(path)
    if not os.path.lexists(path):
        check_parent(path)
        return path
    if not overwrite:
        raise _refuse(path, "exists", f", or {hint} to replace a bag vanav wrote")
    if not is_bag_layout(path):
        raise _refuse(path, "is not a bag (a ROS2 bag folder holds only metadata.yaml and its storage files)", "")
    if not written_by_vanav(path.parent, path.name):
        raise _refuse(path, "is a bag vanav did not write", "")
    return path


def claim_output_dir(path: str | os.PathLike, replaces: tuple[str, ...] = ()) -> Path:
    """Check the output folder ``path`` before any work: it must be a folder vanav can write into
    (or one it can create), and each of ``replaces`` already in it must be something vanav wrote
    (:func:`written_by_vanav`). Nothing is created."""
    path = Path(path)
    if os.path.lexists(path) and not path.is_dir():
        raise InputError(f"{path}: exists and is not a folder (the output goes into a folder)")
    if not path.exists():
        check_parent(path)
        return path
    try:
        fd, probe = tempfile.mkstemp(prefix=".vanav-write-check.", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(f"{path}: cannot write there ({exc.strerror or type(exc).__name__})") from None
    for name in replaces:
        f = path / name
        if os.path.lexists(f) and not written_by_vanav(path, name):
            raise _refuse(f, "exists and is not a vanav output", "")
    return path


def _manifest(folder: Path) -> set[str]:
    try:
        return {ln.strip() for ln in (folder / MANIFEST).read_text(encoding="utf-8").splitlines() if ln.strip()}
    except (OSError, UnicodeDecodeError):
        return set()


def written_by_vanav(folder: str | os.PathLike, name: str) -> bool:
    """Whether ``folder / name`` is something vanav wrote: named in the folder's manifest, or a
    ``trajectory.csv`` with vanav's header."""
    folder = Path(folder)
    if name in _manifest(folder):
        return True
    if name == "trajectory.csv":
        try:
            with open(folder / name, encoding="utf-8") as fh:
                return fh.readline().strip() == ",".join(TRAJECTORY_COLUMNS)
        except (OSError, UnicodeDecodeError):
            return False
    return False


def record_outputs(folder: str | os.PathLike, names) -> None:
    """Add ``names`` (files and folders vanav has just written in ``folder``) to its manifest."""
    folder = Path(folder)
    names = {str(n) for n in names if os.path.lexists(folder / str(n))}
    old = _manifest(folder)
    if not names or names <= old:
        return
    with atomic_write(folder / MANIFEST, "w", encoding="utf-8", newline="\n") as fh:
        fh.write("".join(f"{n}\n" for n in sorted(old | names)))


def regular_file(path: Path, name: str) -> None:
    """Stop with one line unless ``path`` is a regular file (a FIFO blocks a reader for ever, a
    device such as /dev/zero never ends)."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return  # the reader reports what is wrong
    if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):  # a directory: the reader says so
        raise InputError(f"{name}: not a regular file (a pipe, device or socket cannot be read as data)")


def check_parent(path: Path) -> None:
    """That a file or folder can be made at ``path``: its nearest existing ancestor is a writable folder."""
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"{path}: cannot write there ({parent} is not a folder)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{path}: cannot write there ({parent} is not writable)")
