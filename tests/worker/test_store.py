"""The artifact store: atomic, checksummed, and closed to paths from outside."""

from __future__ import annotations

import json
import os
import threading

import numpy as np
import pytest

from service.store import ArtifactNotFound, ArtifactStore, CorruptArtifact, InvalidKey

KEY = "ab" * 32


@pytest.fixture
def store(tmp_path):
    return ArtifactStore(tmp_path / "store")


def test_round_trip(store):
    arrays = {"points": np.random.default_rng(0).random((50, 3)), "labels": np.arange(50, dtype=np.int32)}
    assert store.put("segmentation", KEY, arrays, {"iterations": 3, "nan": float("nan")})
    assert store.exists("segmentation", KEY)
    art = store.get("segmentation", KEY)
    assert set(art.arrays) == {"points", "labels"}
    assert np.array_equal(art.arrays["points"], arrays["points"]) and art.arrays["labels"].dtype == np.int32
    assert art.meta["iterations"] == 3 and np.isnan(art.meta["nan"])
    assert store.get("segmentation", KEY, ["labels"]).arrays.keys() == {"labels"}
    man = store.manifest("segmentation", KEY)
    assert set(man["files"]) == {"points.npy", "labels.npy", "meta.json"}
    assert all(len(e["sha256"]) == 64 for e in man["files"].values())
    # write-once: a second put of the same key changes nothing
    assert not store.put("segmentation", KEY, {"labels": np.zeros(3)}, {})
    assert store.get("segmentation", KEY).arrays["labels"].shape == (50,)
    assert store.keys("segmentation") == [KEY]


def test_a_flipped_byte_is_detected(store):
    store.put("eigen", KEY, {"v": np.arange(1000.0)}, {"k": 1})
    path = store.path("eigen", KEY) / "v.npy"
    data = bytearray(path.read_bytes())
    data[-5] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptArtifact):
        store.get("eigen", KEY)
    assert store.meta("eigen", KEY) == {"k": 1}  # meta.json itself is intact
    moved = store.quarantine("eigen", KEY)
    assert moved is not None and moved.exists() and not store.exists("eigen", KEY)


def test_truncated_meta_and_manifest_are_corrupt(store):
    store.put("grid", KEY, {"phi": np.ones((4, 4, 4))}, {"b": 1.0})
    p = store.path("grid", KEY)
    (p / "meta.json").write_text('{"b": 2.0}')
    with pytest.raises(CorruptArtifact):
        store.meta("grid", KEY)
    (p / "manifest.json").write_text("{not json")
    with pytest.raises(CorruptArtifact):
        store.get("grid", KEY)


def test_half_written_artifact_is_invisible(store, monkeypatch):
    """A writer that dies after writing some files leaves only a temporary directory."""
    calls = {"n": 0}
    real_save = np.save

    def dying_save(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError("disk full")
        return real_save(*a, **k)

    monkeypatch.setattr(np, "save", dying_save)
    with pytest.raises(OSError):
        store.put("grid", KEY, {"a": np.zeros(10), "b": np.zeros(10)}, {})
    monkeypatch.undo()
    assert not store.exists("grid", KEY)
    with pytest.raises(ArtifactNotFound):
        store.get("grid", KEY)
    assert list((store.root / "tmp").iterdir()) == []


def test_concurrent_writers_one_wins(store):
    results = []
    barrier = threading.Barrier(8)

    def write(i):
        barrier.wait()
        results.append(store.put("eigen", KEY, {"v": np.full(10000, 7.0)}, {"writer": i}))

    threads = [threading.Thread(target=write, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results.count(True) == 1
    assert np.all(store.get("eigen", KEY).arrays["v"] == 7.0)


@pytest.mark.parametrize("key", ["../" * 5 + "etc", "AB" * 32, "ab" * 31, "ab" * 32 + "\n", "", "/tmp/x"])
def test_keys_are_hex_only(store, key):
    with pytest.raises(InvalidKey):
        store.path("grid", key)
    with pytest.raises(InvalidKey):
        store.exists("grid", key)


def test_kinds_and_names_are_fixed(store):
    with pytest.raises(InvalidKey):
        store.path("../clouds", KEY)
    with pytest.raises(InvalidKey):
        store.put("grid", KEY, {"../x": np.zeros(1)}, {})
    with pytest.raises(InvalidKey):
        store.put("grid", KEY, {"o": np.array([object()], dtype=object)}, {})
    assert not store.exists("grid", KEY)


def test_arrays_are_never_pickled(store):
    store.put("clouds", KEY, {"points": np.zeros((3, 3))}, {"points": 3})
    header = (store.path("clouds", KEY) / "points.npy").read_bytes()[:10]
    assert header.startswith(b"\x93NUMPY")
    man = json.loads((store.path("clouds", KEY) / "manifest.json").read_text())
    assert man["format"] == "volseg-artifact/1"
    assert os.stat(store.path("clouds", KEY)).st_mode & 0o777
