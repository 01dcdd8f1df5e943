"""Completeness and identity: every file a store's commit wrote is recorded (size, CRC-32C);
a reader refuses a store that lacks one or holds one cut short, naming the array and the file,
and `verify` checks the bytes. Generated over every file of every kind of store here."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline import schema
from pipeline.errors import StoreError
from pipeline.store import Store, manifest
from tests.store.test_store import _write


@pytest.fixture
def store(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setattr(schema, "SHARD_BYTES", 6 * 5 * 3 * 4)  # several shard files
    _write(tmp_path / "s.zarr", [5, 7, 2])
    return tmp_path / "s.zarr"


def _files(path: Path) -> list[str]:
    rels = (p.relative_to(path).as_posix() for p in path.rglob("*") if p.is_file())
    return sorted(r for r in rels if r != "zarr.json")


def test_the_commit_records_every_file_but_the_root(store: Path) -> None:
    s = Store(store)
    assert s.files is not None and sorted(s.files) == _files(store)
    assert len([f for f in s.files if f.startswith("data/cam/c/")]) == 4
    for rel, (size, crc) in s.files.items():
        assert (store / rel).stat().st_size == size and len(str(crc)) == 8
    assert s.verify() > 0
    assert s.content == manifest.content_id(s.files) and len(s.content) == 32


def test_each_file_missing_or_cut_short_is_refused_by_name(store: Path, tmp_path: Path) -> None:
    rels = _files(store)
    assert len(rels) >= 8  # shards, array metadata, meta arrays
    for i, rel in enumerate(rels):
        for damage in ("missing", "truncated"):
            copy = tmp_path / f"c{i}-{damage}.zarr"
            shutil.copytree(store, copy)
            target = copy / rel
            if damage == "missing":
                target.unlink()
            else:
                target.write_bytes(target.read_bytes()[:-1])
            array = rel.split("/c/")[0] if "/c/" in rel else rel.rsplit("/", 1)[0]
            with pytest.raises(StoreError) as err:
                Store(copy)
            msg = str(err.value)
            assert str(copy) in msg and array in msg and rel in msg, msg
            assert ("lacks its file" if damage == "missing" else "bytes, not the") in msg
            assert "\n" not in msg


def test_verify_checks_every_byte(store: Path) -> None:
    shard = store / "data/cam/c/1/0/0/0"
    data = bytearray(shard.read_bytes())
    data[3] ^= 0xFF  # same size: open cannot tell, the checksum can
    shard.write_bytes(bytes(data))
    s = Store(store)
    with pytest.raises(StoreError, match=r"data/cam's file data/cam/c/1/0/0/0 does not hold"):
        s.verify()


def test_a_store_from_before_the_record_reads_with_a_warning(
    store: Path, caplog: pytest.LogCaptureFixture
) -> None:
    root = store / "zarr.json"
    meta = json.loads(root.read_text())
    del meta["attributes"][schema.ATTR_FILES]
    root.write_text(json.dumps(meta))
    s = Store(store)
    assert s.files is None and s.content is None
    assert "written before stores recorded their files" in caplog.text
    np.testing.assert_array_equal(s.episode_ends, [5, 12, 14])


@pytest.mark.parametrize("bad", [[], {"a": [1]}, {"a": ["1", "x"]}, "files", {"a": [1, 2]}])
def test_a_damaged_record_is_refused(store: Path, bad: object) -> None:
    root = store / "zarr.json"
    meta = json.loads(root.read_text())
    meta["attributes"][schema.ATTR_FILES] = bad
    root.write_text(json.dumps(meta))
    with pytest.raises(StoreError, match="is not a file record"):
        Store(store)
