"""The artifact store: a directory shared by the API and the workers.

Every artifact is one directory ``<root>/<kind>/<key[:2]>/<key>/`` holding

* one ``<name>.npy`` per array (``numpy.save``, never pickled),
* ``meta.json`` (the stage's JSON metadata),
* ``manifest.json``: format version, kind, key, and the SHA-256 and size of every
  other file.

An artifact is written into a fresh temporary directory under ``<root>/tmp`` and
renamed into place in one ``rename(2)``, so a reader sees either nothing or the
complete artifact; a crash leaves only a stray temporary directory.  Reads verify
the checksums of the files they load and raise :class:`CorruptArtifact` on a
mismatch.  Keys are content hashes (64 lowercase hex digits) and kinds a fixed
list, both validated before any path is built, so nothing a client sends ever
becomes a path.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import secrets
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: The kinds of artifact: uploaded clouds, the outputs of the three stages, and what one upload of a
#: cloud brought besides its points (its file's name and format, its per-point properties), which
#: is the uploader's: the same points from another file are the same cloud, not the same upload.
KINDS = ("clouds", "grid", "eigen", "segmentation", "uploads")
FORMAT = "volseg-artifact/1"
_KEY_RE = re.compile(r"^[0-9a-f]{64}$")
_NAME_RE = re.compile(r"^[A-Za-z0-9_]{1,64}$")
_CHUNK = 1 << 20


class StoreError(Exception):
    """Base of the store's errors."""


class InvalidKey(StoreError, ValueError):
    """A kind, key or array name that is not one the store accepts."""


class ArtifactNotFound(StoreError, KeyError):
    pass


class CorruptArtifact(StoreError):
    """A file of an artifact does not match its manifest (or the manifest is unreadable)."""


def is_key(value: str) -> bool:
    return isinstance(value, str) and bool(_KEY_RE.fullmatch(value))


def _check(kind: str, key: str) -> None:
    if kind not in KINDS:
        raise InvalidKey(f"unknown artifact kind {kind!r}")
    if not is_key(key):
        raise InvalidKey("artifact keys are 64 lowercase hexadecimal digits")


def _sha256_file(path: Path) -> tuple[str, int]:
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)
            n += len(chunk)
    return h.hexdigest(), n


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


@dataclass
class Artifact:
    kind: str
    key: str
    arrays: dict[str, np.ndarray]
    meta: dict


class ArtifactStore:
    """Content-addressed, write-once artifacts under ``root``."""

    def __init__(self, root: str | os.PathLike, *, fsync: bool = True):
        self.root = Path(root).expanduser().resolve()
        self.fsync = fsync
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "tmp").mkdir(exist_ok=True)

    # ------------------------------------------------------------------ paths
    def path(self, kind: str, key: str) -> Path:
        _check(kind, key)
        return self.root / kind / key[:2] / key

    def exists(self, kind: str, key: str) -> bool:
        return (self.path(kind, key) / "manifest.json").is_file()

    # ------------------------------------------------------------------ write
    def put(self, kind: str, key: str, arrays: dict[str, np.ndarray], meta: dict) -> bool:
        """Write an artifact atomically.  Returns False if it already existed (then nothing changes)."""
        final = self.path(kind, key)
        if final.exists():
            return False
        for name in arrays:
            if not _NAME_RE.fullmatch(name) or name in ("meta", "manifest"):
                raise InvalidKey(f"bad array name {name!r}")
        tmp = self.root / "tmp" / f"{kind}-{key[:16]}-{secrets.token_hex(8)}"
        tmp.mkdir(parents=True)
        try:
            files: dict[str, dict] = {}
            for name, arr in arrays.items():
                arr = np.asarray(arr)
                if arr.dtype.hasobject:
                    raise InvalidKey(f"array {name!r} has an object dtype (would need pickle)")
                p = tmp / f"{name}.npy"
                with open(p, "wb") as fh:
                    np.save(fh, arr, allow_pickle=False)
                    fh.flush()
                    if self.fsync:
                        os.fsync(fh.fileno())
                files[p.name] = self._entry(p)
            p = tmp / "meta.json"
            with open(p, "w", encoding="utf-8") as fh:
                json.dump(meta, fh, allow_nan=True, sort_keys=True)
                fh.flush()
                if self.fsync:
                    os.fsync(fh.fileno())
            files[p.name] = self._entry(p)
            manifest = {"format": FORMAT, "kind": kind, "key": key, "created": time.time(), "files": files}
            with open(tmp / "manifest.json", "w", encoding="utf-8") as fh:
                json.dump(manifest, fh, sort_keys=True, indent=1)
                fh.flush()
                if self.fsync:
                    os.fsync(fh.fileno())
            if self.fsync:
                _fsync_dir(tmp)
            final.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.rename(tmp, final)
            except OSError:
                if final.exists():  # another writer won the race: same content by construction
                    return False
                raise
            if self.fsync:
                _fsync_dir(final.parent)
            return True
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)

    @staticmethod
    def _entry(path: Path) -> dict:
        digest, size = _sha256_file(path)
        return {"sha256": digest, "bytes": size}

    # ------------------------------------------------------------------ read
    def manifest(self, kind: str, key: str) -> dict:
        p = self.path(kind, key) / "manifest.json"
        try:
            with open(p, encoding="utf-8") as fh:
                man = json.load(fh)
        except FileNotFoundError:
            raise ArtifactNotFound(f"{kind}/{key}") from None
        except (OSError, ValueError) as exc:
            raise CorruptArtifact(f"{kind}/{key}: unreadable manifest ({exc})") from exc
        if not isinstance(man, dict) or man.get("format") != FORMAT or man.get("key") != key:
            raise CorruptArtifact(f"{kind}/{key}: manifest does not describe this artifact")
        return man

    def _read_verified(self, kind: str, key: str, man: dict, filename: str) -> bytes:
        entry = man["files"].get(filename)
        if entry is None:
            raise ArtifactNotFound(f"{kind}/{key}/{filename}")
        p = self.path(kind, key) / filename
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            raise CorruptArtifact(f"{kind}/{key}: {filename} is missing") from None
        if len(data) != entry["bytes"] or hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise CorruptArtifact(f"{kind}/{key}: {filename} does not match its checksum")
        return data

    def meta(self, kind: str, key: str) -> dict:
        man = self.manifest(kind, key)
        try:
            return json.loads(self._read_verified(kind, key, man, "meta.json"))
        except ValueError as exc:  # pragma: no cover - checksum passed, so only a bad writer
            raise CorruptArtifact(f"{kind}/{key}: meta.json is not JSON") from exc

    def array_names(self, kind: str, key: str) -> list[str]:
        man = self.manifest(kind, key)
        return sorted(f[:-4] for f in man["files"] if f.endswith(".npy"))

    def get(self, kind: str, key: str, names: list[str] | None = None) -> Artifact:
        """Load (some of) the arrays of an artifact and its meta, each checksum verified."""
        man = self.manifest(kind, key)
        all_names = [f[:-4] for f in man["files"] if f.endswith(".npy")]
        wanted = all_names if names is None else list(names)
        arrays: dict[str, np.ndarray] = {}
        for name in wanted:
            if name not in all_names:
                raise ArtifactNotFound(f"{kind}/{key}: no array {name!r}")
            data = self._read_verified(kind, key, man, f"{name}.npy")
            try:
                arrays[name] = np.load(io.BytesIO(data), allow_pickle=False)
            except ValueError as exc:  # pragma: no cover - checksum passed
                raise CorruptArtifact(f"{kind}/{key}: {name}.npy unreadable ({exc})") from exc
        meta = json.loads(self._read_verified(kind, key, man, "meta.json"))
        return Artifact(kind, key, arrays, meta)

    # ------------------------------------------------------------------ housekeeping
    def quarantine(self, kind: str, key: str) -> Path | None:
        """Move a (corrupt) artifact out of the way so that it is recomputed; returns where it went."""
        src = self.path(kind, key)
        if not src.exists():
            return None
        dst = self.root / "corrupt" / f"{kind}-{key}-{int(time.time())}-{secrets.token_hex(4)}"
        dst.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.rename(src, dst)
        except FileNotFoundError:  # pragma: no cover - someone else moved it
            return None
        return dst

    def delete(self, kind: str, key: str) -> bool:
        src = self.path(kind, key)
        if not src.exists():
            return False
        trash = self.root / "tmp" / f"delete-{key[:16]}-{secrets.token_hex(8)}"
        os.rename(src, trash)
        shutil.rmtree(trash, ignore_errors=True)
        return True

    def keys(self, kind: str) -> list[str]:
        if kind not in KINDS:
            raise InvalidKey(f"unknown artifact kind {kind!r}")
        base = self.root / kind
        if not base.is_dir():
            return []
        return sorted(p.name for p in base.glob("??/*") if is_key(p.name) and (p / "manifest.json").is_file())

    def writable(self) -> bool:
        """True when a file can be created in the store (readiness check)."""
        try:
            p = self.root / "tmp" / f"probe-{secrets.token_hex(4)}"
            p.write_bytes(b"")
            p.unlink()
            return True
        except OSError:
            return False
