"""The output folder of a build: what in it belongs to nmpcgen, the build's lock, staging and commit.

A folder is nmpcgen's only when it holds a valid nmpcgen manifest (or the journal of an interrupted
build, see below); a build then replaces or removes only the files that manifest lists and leaves
every other file alone.  A folder that is not empty and holds no valid manifest is refused with a
:class:`ConfigError` naming its files, before anything is written.

A build renders and compiles everything in ``<out>/.nmpcgen-staging/`` and then commits:

1. it writes the journal ``<out>/.nmpcgen-build.json`` (every file the old and the new manifest list),
2. removes the old ``manifest.json``,
3. moves each new file into place (``os.replace``, atomic per file; an unchanged file keeps its
   timestamp, so ``make`` stays incremental) and removes the old files the new manifest drops,
4. moves the new ``manifest.json`` into place (atomic) and removes the journal.

A build killed at any point leaves no ``manifest.json`` beside files of another generation, so
``inspect``, ``load`` and ``pack`` refuse the folder; the next build takes the journal for the
manifest it lost and finishes the job.  Builds into one folder exclude each other through an
advisory lock (``flock``) on the folder itself: the second fails at once with a
:class:`BuildError` that says so.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import shutil
from pathlib import Path

from .artefact import _HEX64, MANIFEST, manifest_problem, safe_relative
from .errors import BuildError, ConfigError

STAGING = ".nmpcgen-staging"
JOURNAL = ".nmpcgen-build.json"


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        return exc


def owned_files(out_dir) -> tuple[dict[str, str] | None, str]:
    """({file: sha256} nmpcgen may replace or remove in ``out_dir``, why not): the files its valid
    manifest lists, or those an interrupted build's journal names; (None, reason) when the folder
    holds neither."""
    out = Path(out_dir)
    reasons = []
    for fname, what in ((MANIFEST, "manifest"), (JOURNAL, "journal")):
        path = out / fname
        if not path.is_file():
            continue
        data = _read_json(path)
        if isinstance(data, Exception):
            reasons.append(f"{fname} is not valid JSON")
            continue
        if what == "journal":
            files = data.get("files") if isinstance(data, dict) else None
            if (
                isinstance(data, dict)
                and data.get("format") == 1
                and isinstance(files, dict)
                and all(safe_relative(f) and isinstance(d, str) and _HEX64.match(d) for f, d in files.items())
            ):
                return dict(files), ""
            reasons.append(f"{fname} is not an nmpcgen build journal")
            continue
        problem = manifest_problem(data)
        if problem is None:
            return dict(data["sha256"]["files"]), ""
        reasons.append(f"{fname} is not an nmpcgen manifest ({problem})")
    return None, "; ".join(reasons) or f"no {MANIFEST}"


def listing(out_dir) -> list[str]:
    """Every file (and symbolic link) under ``out_dir``, relative and sorted, the build's own staging
    folder and journal left out."""
    out = Path(out_dir)
    found = []
    for root, dirs, files in os.walk(out):
        rel_root = Path(root).relative_to(out)
        if rel_root == Path("."):
            dirs[:] = [d for d in dirs if d != STAGING]
        for d in dirs:
            if (Path(root) / d).is_symlink():
                found.append((rel_root / d).as_posix())
        for f in files:
            rel = (rel_root / f).as_posix()
            if rel != JOURNAL:
                found.append(rel)
        if not files and not dirs and rel_root != Path("."):
            found.append(rel_root.as_posix() + "/")
    return sorted(found)


def _existing_ancestor(path: Path) -> Path:
    p = path
    while not p.exists() and not p.is_symlink():
        if p.parent == p:
            break
        p = p.parent
    return p


def check_output(out_dir) -> dict[str, str]:
    """Check that a build may write ``out_dir``; returns the files it may replace or remove there
    ({name: sha256 when generated}).

    Raises :class:`ConfigError` (exit 2) when the path or one of its parents is a file, the
    folder cannot be written, or it holds files and no valid nmpcgen manifest (the message names
    the files; nothing is changed)."""
    out = Path(out_dir)
    if out.is_symlink() and not out.is_dir():
        raise ConfigError(f"output folder {out}: is a dangling symbolic link; expected a folder")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"output folder {out}: exists and is not a folder")
    anc = _existing_ancestor(out)
    if not anc.is_dir():
        raise ConfigError(f"output folder {out}: {anc} is a file, not a folder")
    if not os.access(anc, os.W_OK | os.X_OK) or _read_only_fs(anc):
        raise ConfigError(f"output folder {out}: {anc} is not writable")
    if not out.is_dir():
        return {}
    owned, why = owned_files(out)
    present = listing(out)
    if owned is None:
        if present:
            shown = ", ".join(present[:8]) + (f" and {len(present) - 8} more" if len(present) > 8 else "")
            raise ConfigError(
                f"output folder {out}: not empty and not an nmpcgen artefact ({why}); refusing "
                f"to write into it; its files: {shown}. Choose an empty or new folder"
            )
        return {}
    return owned


def _read_only_fs(path: Path) -> bool:
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except OSError:
        return False


def _check_parents(out: Path, rel: str) -> None:
    p = out
    for part in Path(rel).parts[:-1]:
        p = p / part
        if p.is_symlink() or (p.exists() and not p.is_dir()):
            raise ConfigError(
                f"output folder {out}: {p} is a symbolic link or a file where the artefact "
                f"needs a folder; refusing to write through it"
            )
    target = out / rel
    if target.is_dir() and not target.is_symlink():
        raise ConfigError(f"output folder {out}: {target} is a folder where the artefact writes a file")


@contextlib.contextmanager
def build_lock(out_dir):
    """Create ``out_dir`` if needed and hold the build lock on it; yields True when this call
    created the folder."""
    out = Path(out_dir)
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
    except OSError as exc:
        raise ConfigError(f"output folder {out}: cannot create or open it ({exc.strerror})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise BuildError(
                    f"output folder {out}: another nmpcgen build is writing it; wait for that "
                    f"build to finish and try again"
                ) from None
            raise
        yield created
    finally:
        os.close(fd)


def new_staging(out_dir) -> Path:
    staging = Path(out_dir) / STAGING
    shutil.rmtree(staging, ignore_errors=True)  # left by a killed build (we hold the lock)
    staging.mkdir()
    return staging


def discard(out_dir, created: bool) -> None:
    """Remove the staging folder (and ``out_dir`` itself when the build created it and it is empty)."""
    out = Path(out_dir)
    shutil.rmtree(out / STAGING, ignore_errors=True)
    if created:
        with contextlib.suppress(OSError):
            out.rmdir()


def _write_journal(out: Path, files: dict) -> None:
    tmp = out / (JOURNAL + ".tmp")
    tmp.write_text(json.dumps({"format": 1, "files": dict(sorted(files.items()))}, indent=1) + "\n")
    os.replace(tmp, out / JOURNAL)


def _same(a: Path, b: Path) -> bool:
    try:
        return (
            b.is_file()
            and not b.is_symlink()
            and a.stat().st_size == b.stat().st_size
            and a.read_bytes() == b.read_bytes()
        )
    except OSError:
        return False


def _sha256(path: Path) -> str | None:
    import hashlib

    try:
        return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() and not path.is_symlink() else None
    except OSError:
        return None


def commit(out_dir, staging, owned: dict[str, str]) -> None:
    """Move the staged artefact (its manifest lists its files) into ``out_dir``: the journal, the old
    manifest out, the files, the files of the old generation that the new one drops (only while
    they hold what was generated), the manifest last.  A file the new artefact would write over
    that the old manifest does not list is refused (:class:`ConfigError`) before anything moves."""
    out, staging = Path(out_dir), Path(staging)
    man = json.loads((staging / MANIFEST).read_text())
    new = dict(man["sha256"]["files"])
    for rel in sorted(set(new) | set(owned)):
        _check_parents(out, rel)
    clash = [
        rel
        for rel in sorted(new)
        if rel not in owned
        and rel != MANIFEST
        and ((out / rel).exists() or (out / rel).is_symlink())
        and _sha256(out / rel) != new[rel]
    ]
    if clash:
        raise ConfigError(
            f"output folder {out}: the artefact would overwrite {', '.join(clash)}, which its "
            f"manifest does not list (not nmpcgen's); move them away or choose another folder"
        )
    try:
        _write_journal(out, {**owned, **new})
        (out / MANIFEST).unlink(missing_ok=True)
        for rel in sorted(new):
            src, dst = staging / rel, out / rel
            if _same(src, dst):
                continue
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)
        for rel in sorted(set(owned) - set(new) - {MANIFEST}):
            dst = out / rel
            if _sha256(dst) == owned[rel]:  # still as generated; a file changed since is left alone
                dst.unlink()
            with contextlib.suppress(OSError):  # a folder the old generation had (runner/), if now empty
                for parent in list(Path(rel).parents)[:-1]:
                    (out / parent).rmdir()
        os.replace(staging / MANIFEST, out / MANIFEST)
        (out / JOURNAL).unlink(missing_ok=True)
    except PermissionError as exc:
        raise ConfigError(f"output folder {out}: cannot write {exc.filename} ({exc.strerror})") from None
