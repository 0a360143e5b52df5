"""Files that make a run resumable: per-iteration checkpoints and per-iteration JSON lines.

Layout (per learner ``<run-dir>/<name>/``, name ``agent_<q>`` or ``central``)::

    checkpoints/iteration_000004.pt   the learner's state after 4 completed iterations
    checkpoint.pt                     a hard link to the newest of them (same bytes)
    metrics.jsonl                     one line per completed iteration

Every checkpoint is written to a temporary file in the same directory, fsynced and renamed
over its final name (``os.replace``), so a file with the final name is always complete; a
process killed mid-write leaves at most a ``*.tmp<pid>`` file, which the next start removes.
Each learner keeps its last :data:`KEEP_CHECKPOINTS` checkpoints: the lockstep rollout lets no
learner complete iteration k+1 before every learner has completed k (each needs everyone's
actions of iteration k+1), so the iterations completed by any two learners differ by at most
one, and the newest iteration every learner has is always among each learner's last two.

``matrpo-run --resume`` restarts every process at :func:`resume_point`, the last iteration that
every learner has a checkpoint of and the env server has a returns line for. No torch here:
the launcher imports this module and must start fast.

Each process's folder (``agent_<q>/``, ``central/``, ``env_server/``, the launcher's ``logs/``)
is private to the user running it: :func:`private_dir` makes it 0700 (and everything already in
it 0700 / 0600, whatever an earlier run left), and every file written here is created 0600
(:func:`atomic_write`, :func:`open_private`); only ``config.json`` is written readable
(``mode=PUBLIC_FILE``), as it holds no private data.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO, BinaryIO

log = logging.getLogger("run_contract.rundir")

KEEP_CHECKPOINTS = 2
"""checkpoints kept per learner (see the module docstring for why two suffice)."""
CHECKPOINT_DIR = "checkpoints"
LATEST = "checkpoint.pt"
_NAME = re.compile(r"iteration_(\d+)\.pt")
_TMP = ".tmp"
PRIVATE_DIR = 0o700
"""the mode of a process's own folder (and of its subfolders)."""
PRIVATE_FILE = 0o600
"""the mode of every file a process writes in its folder (checkpoints, JSON lines, logs)."""
PUBLIC_FILE = 0o644
"""the mode of a file every process (and user) may read: config.json (less a umask)."""


def private_dir(path: Path) -> Path:
    """Create directory ``path`` (and missing parents) and make it private: ``path`` and every
    directory in it 0700, every file in it 0600, also what an earlier run left with wider modes
    (symbolic links are neither followed nor changed). Returns ``path``."""
    path = Path(path)
    path.mkdir(mode=PRIVATE_DIR, parents=True, exist_ok=True)
    os.chmod(path, PRIVATE_DIR)
    for root, dirs, files in os.walk(path):
        for name in dirs:
            if not os.path.islink(os.path.join(root, name)):
                os.chmod(os.path.join(root, name), PRIVATE_DIR)
        for name in files:
            if not os.path.islink(os.path.join(root, name)):
                os.chmod(os.path.join(root, name), PRIVATE_FILE)
    return path


def open_private(path: Path, mode: str = "a", encoding: str | None = None) -> IO:
    """Open ``path`` for writing (``mode`` "a"/"w", text or with "b" binary) as a 0600 file:
    created 0600 if new, made 0600 if it exists (a symbolic link there is refused, not
    followed)."""
    if mode.replace("b", "") not in ("a", "w"):
        raise ValueError(f"open_private: mode {mode!r} is not a write mode")
    flags = os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | (os.O_APPEND if "a" in mode else os.O_TRUNC)
    fd = os.open(path, flags, PRIVATE_FILE)
    try:
        os.fchmod(fd, PRIVATE_FILE)
        return os.fdopen(fd, mode, encoding=encoding)
    except BaseException:
        os.close(fd)
        raise


def checkpoint_path(out_dir: Path, iteration: int) -> Path:
    """Where a learner's state after ``iteration`` completed iterations lives."""
    return Path(out_dir) / CHECKPOINT_DIR / f"iteration_{iteration:06d}.pt"


def temp_path(path: Path) -> Path:
    """The temporary name a file is written under before its atomic rename."""
    return path.with_name(f"{path.name}{_TMP}{os.getpid()}")


def atomic_write(
    path: Path, data: bytes | Callable[[BinaryIO], object], mode: int = PRIVATE_FILE
) -> None:
    """Write ``data`` (bytes, or a function that writes to the open file) to ``path`` so that
    ``path`` is never half-written: to :func:`temp_path` in the same directory, fsynced, then
    renamed over ``path``. A failure removes the temporary and re-raises; a kill mid-write
    leaves at most the temporary, which :func:`prepare_learner_dir` removes.

    The file is created with ``mode``: :data:`PRIVATE_FILE` (0600, exactly) unless the caller
    asks for :data:`PUBLIC_FILE`; a missing parent directory of a private file is created 0700."""
    path = Path(path)
    private = not mode & 0o077
    path.parent.mkdir(mode=PRIVATE_DIR if private else 0o777, parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW
        with os.fdopen(os.open(tmp, flags, mode), "wb") as f:
            if private:
                os.fchmod(f.fileno(), mode)
            if isinstance(data, bytes):
                f.write(data)
            else:
                data(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def fsync_dir(path: Path) -> None:
    """Make a rename in directory ``path`` durable (best effort: not every OS allows it)."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def completed(out_dir: Path) -> list[int]:
    """Iterations a learner has complete checkpoints of (ascending; temporaries ignored)."""
    folder = Path(out_dir) / CHECKPOINT_DIR
    if not folder.is_dir():
        return []
    found = (_NAME.fullmatch(p.name) for p in folder.iterdir())
    return sorted(int(m.group(1)) for m in found if m)


def jsonl_iterations(path: Path) -> list[int]:
    """The ``iteration`` of every complete JSON line of ``path`` (a torn last line is skipped)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        return []
    out = []
    for line in text.splitlines(keepends=True):
        if not line.endswith("\n"):
            break
        with contextlib.suppress(ValueError, TypeError, KeyError):
            out.append(int(json.loads(line)["iteration"]))
    return out


def resume_point(run_dir: Path, learners: Iterable[str]) -> int:
    """The last iteration k every learner has a checkpoint of and the env server has recorded
    iterations 0..k-1 for (0: start from scratch)."""
    run_dir = Path(run_dir)
    common = {0}
    sets = [set(completed(run_dir / name)) | {0} for name in learners]
    if sets:
        common = set.intersection(*sets)
    recorded = jsonl_iterations(run_dir / "env_server" / "returns.jsonl")
    env_done = 0
    while env_done in recorded:  # iterations 0..env_done-1 all recorded
        env_done += 1
    return max(k for k in common if k <= env_done)


def held_run(run_dir: Path) -> str | None:
    """What of a run ``run_dir`` already holds, for a refusal to start over it (None: nothing,
    e.g. a fresh folder, or only a config.json): the iterations the env server recorded, else
    the folders with checkpoints (of any learner names: the run may have had another mode)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return None
    recorded = jsonl_iterations(run_dir / "env_server" / "returns.jsonl")
    if recorded:
        return f"{len(recorded)} iteration(s) in env_server/returns.jsonl"
    folders = sorted(p.name for p in run_dir.iterdir() if p.is_dir() and completed(p))
    return f"checkpoints in {', '.join(folders)}" if folders else None


def truncate_jsonl(path: Path, iteration: int) -> int:
    """Keep only the complete lines of ``path`` with ``iteration`` < the given one (atomic
    rewrite; untouched when nothing goes). Returns the number of lines kept."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return 0
    lines = text.splitlines(keepends=True)
    kept = []
    for line in lines:
        try:
            ok = line.endswith("\n") and int(json.loads(line)["iteration"]) < iteration
        except (ValueError, TypeError, KeyError):
            ok = False
        if ok:
            kept.append(line)
    if len(kept) == len(lines):
        return len(kept)
    atomic_write(path, "".join(kept).encode("utf-8"))
    log.info("%s: kept %d of %d lines (iterations < %d)", path, len(kept), len(lines), iteration)
    return len(kept)


def prepare_learner_dir(out_dir: Path, iteration: int) -> None:
    """Before (re)starting a learner at ``iteration``: make its folder private
    (:func:`private_dir`), drop leftover temporaries, checkpoints of later iterations (an
    abandoned continuation) and metrics lines of iterations >= it."""
    out_dir = private_dir(out_dir)
    folder = out_dir / CHECKPOINT_DIR
    for parent in (out_dir, folder):
        if parent.is_dir():
            for p in parent.iterdir():
                if _TMP in p.name:
                    p.unlink(missing_ok=True)
    for k in completed(out_dir):
        if k > iteration:
            checkpoint_path(out_dir, k).unlink(missing_ok=True)
    if iteration == 0:
        (out_dir / LATEST).unlink(missing_ok=True)
    else:
        link_latest(checkpoint_path(out_dir, iteration), out_dir / LATEST)
    truncate_jsonl(out_dir / "metrics.jsonl", iteration)


def link_latest(source: Path, latest: Path) -> None:
    """Point ``latest`` at ``source`` atomically (hard link renamed over it; copy if links are
    not supported)."""
    tmp = temp_path(latest)
    tmp.unlink(missing_ok=True)
    try:
        os.link(source, tmp)  # the same inode: the source's mode (0600)
    except OSError:
        with open_private(tmp, "wb") as f:
            f.write(Path(source).read_bytes())
    os.replace(tmp, latest)


def prune(out_dir: Path, keep: int = KEEP_CHECKPOINTS) -> None:
    """Delete all but the newest ``keep`` checkpoints of a learner."""
    for k in completed(out_dir)[:-keep]:
        checkpoint_path(out_dir, k).unlink(missing_ok=True)
