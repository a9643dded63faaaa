"""bank: npz round trip without pickle, atomic writes, model-hash check, unreadable files."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from service.engine.checks import ShapeError
from service.engine.match.bank import (
    BANK_FORMAT_VERSION,
    DENSE_FORMAT_VERSION,
    CompactBank,
    TemplateBank,
    compact_bank,
    load_bank,
    save_bank,
)
from service.engine.match.mapped import mapping_of
from service.engine.match.matching import l2_normalise
from service.errors import BankMismatch, InvalidInput

MODEL_HASH = "ab" * 32


def make_bank(n: int = 6, seed: int = 0, model_hash: str = MODEL_HASH) -> TemplateBank:
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    return TemplateBank(
        descriptors=l2_normalise(rng.normal(size=(n, 4, 5, 8))).astype(np.float32),
        masks=rng.random((n, 4, 5)) < 0.5,
        R_m2c=q,
        view_index=np.arange(n) // 2,
        inplane_deg=np.tile([0.0, 180.0], n // 2),
        boxes=rng.uniform(0, 100, size=(n, 4)),
        meta={
            "model_hash": model_hash,
            "model_name": "tiny",
            "focal_px": 400.0,
            "distance_mm": 612.5,
            "render_size": 256,
            "views": "upper-0",
            "inplane_step_deg": 180.0,
            "crop_margin": 1.1,
            "diameter_mm": 123.4,
            "name": "box é",
        },
    )


def save_dense(path: Path, bank: TemplateBank) -> None:
    """Write ``bank`` as format 1 did (dense float16 descriptors and masks): the banks on users' disks."""
    meta = dict(bank.meta, format_version=DENSE_FORMAT_VERSION)
    np.savez(path, descriptors=bank.descriptors.astype(np.float16), masks=bank.masks.astype(bool),
             R_m2c=bank.R_m2c.astype(np.float64), view_index=bank.view_index.astype(np.int32),
             inplane_deg=bank.inplane_deg.astype(np.float32), boxes=bank.boxes.astype(np.float32),
             meta_json=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))


def assert_same_served_bank(loaded: CompactBank, expected: CompactBank) -> None:
    got, want = loaded.prepared, expected.prepared
    for name in ("codes", "scales", "locations", "offsets"):
        np.testing.assert_array_equal(getattr(got.masked, name), getattr(want.masked, name))
    assert got.masked.dense_shape == want.masked.dense_shape
    for name in ("basis", "coarse_basis", "fine_codes", "fine_scales", "coarse"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    for name in ("R_m2c", "view_index", "inplane_deg", "boxes"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(expected, name))


@pytest.mark.parametrize("mmap", [False, True])
def test_round_trip(tmp_path: Path, mmap: bool):
    """Saved (format 3) and loaded, a bank is served exactly as the dense bank it came from would be: the
    same int8 rows, bases and re-derived pre-stages, the same poses and meta."""
    bank = make_bank()
    path = tmp_path / "nested" / "dir" / "bank.npz"
    save_bank(path, bank)
    loaded = load_bank(path, expected_model_hash=MODEL_HASH, mmap=mmap)
    assert isinstance(loaded, CompactBank) and len(loaded) == len(bank) and loaded.grid == (4, 5)
    assert_same_served_bank(loaded, compact_bank(bank))
    masked = loaded.prepared.masked
    assert masked.codes.dtype == np.int8
    assert (mapping_of(masked.codes) is not None) == mmap
    # the int8 rows stand for the bank's descriptors at its masks' locations
    restored = masked.codes.astype(np.float32) * masked.scales[:, None]
    np.testing.assert_allclose(restored, bank.descriptors[bank.masks], atol=0.02)
    np.testing.assert_array_equal(masked.mask_sizes(), bank.masks.reshape(len(bank), -1).sum(axis=1))
    assert loaded.R_m2c.dtype == np.float64 and loaded.view_index.dtype == np.int32
    assert loaded.inplane_deg.dtype == np.float32 and loaded.boxes.dtype == np.float32
    assert loaded.meta == dict(bank.meta, format_version=BANK_FORMAT_VERSION, grid=[4, 5])
    assert loaded.model_hash == MODEL_HASH
    # saving does not alter the bank in memory; a loaded bank saves to the same file again
    assert "format_version" not in bank.meta
    save_bank(tmp_path / "again.npz", loaded)
    assert_same_served_bank(load_bank(tmp_path / "again.npz"), loaded)


def test_cell_points_round_trip_and_format_2_banks_load_without_them(tmp_path: Path):
    """Format 3 stores each masked row's cell point (float16, in the rows' order); a format 2 file (the same
    without them) still loads, with ``cell_points`` None, so the engine serves it with the templates' pose."""
    bank = make_bank(seed=3)
    rng = np.random.default_rng(3)
    bank.points = rng.uniform(-50, 50, size=(*bank.masks.shape, 3)).astype(np.float16)
    bank.points[0, 0, 0] = np.nan
    save_bank(tmp_path / "v3.npz", bank)
    for mmap in (False, True):
        loaded = load_bank(tmp_path / "v3.npz", expected_model_hash=MODEL_HASH, mmap=mmap)
        assert loaded.meta["format_version"] == BANK_FORMAT_VERSION == 3
        assert loaded.cell_points is not None and loaded.cell_points.dtype == np.float16
        assert (mapping_of(loaded.cell_points) is not None) == mmap  # mapped with the rows: no process memory
        np.testing.assert_array_equal(loaded.cell_points, bank.points[bank.masks])
    with pytest.raises(ShapeError):
        CompactBank(loaded.prepared, loaded.grid, loaded.R_m2c, loaded.view_index, loaded.inplane_deg,
                    loaded.boxes, loaded.meta, cell_points=np.zeros((3, 3)))
    # a format 2 file: rewrite the archive without the member and with the old version
    with np.load(tmp_path / "v3.npz") as data:
        members = {name: data[name] for name in data.files if name != "cell_points"}
    meta = json.loads(bytes(members["meta_json"]).decode())
    members["meta_json"] = np.frombuffer(json.dumps(dict(meta, format_version=2)).encode(), dtype=np.uint8)
    np.savez(tmp_path / "v2.npz", **members)
    old = load_bank(tmp_path / "v2.npz", expected_model_hash=MODEL_HASH, mmap=True)
    assert old.cell_points is None and old.meta["format_version"] == 2
    assert_same_served_bank(old, compact_bank(bank))


def test_format_1_banks_are_converted_on_load(tmp_path: Path):
    """A dense (format 1) bank still loads, served as if it had been saved in format 2 (and mmap, which it
    cannot honour, reads it whole)."""
    bank = make_bank(seed=5)
    path = tmp_path / "old.npz"
    save_dense(path, bank)
    for mmap in (False, True):
        loaded = load_bank(path, expected_model_hash=MODEL_HASH, mmap=mmap)
        dense = TemplateBank(bank.descriptors.astype(np.float16), bank.masks, bank.R_m2c, bank.view_index,
                             bank.inplane_deg.astype(np.float32), bank.boxes.astype(np.float32), bank.meta)
        assert_same_served_bank(loaded, compact_bank(dense))
        assert loaded.meta["format_version"] == DENSE_FORMAT_VERSION
    with pytest.raises(BankMismatch):
        load_bank(path, expected_model_hash="ef" * 32)


def test_compact_file_is_smaller_than_the_dense_one(tmp_path: Path):
    """Only masked locations, one byte per value (plus the bases, fixed in size): at D = 64 and masks
    covering half the grid, under 40 % of the dense float16 file."""
    rng = np.random.default_rng(7)
    n = 1000
    bank = make_bank(n=n)
    bank.descriptors = l2_normalise(rng.normal(size=(n, 8, 8, 64))).astype(np.float32)
    bank.masks = rng.random((n, 8, 8)) < 0.5
    save_bank(tmp_path / "new.npz", bank)
    save_dense(tmp_path / "old.npz", bank)
    assert (tmp_path / "new.npz").stat().st_size < 0.4 * (tmp_path / "old.npz").stat().st_size


def test_mapped_member_corruption_is_caught(tmp_path: Path):
    """A memory-mapped member is never read by zipfile, so its CRC is checked on load instead."""
    path = tmp_path / "bank.npz"
    save_bank(path, make_bank())
    data = bytearray(path.read_bytes())
    start = data.index(b"\x93NUMPY") + 140  # inside the first member's (codes') payload
    data[start] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(InvalidInput, match="corrupt|CRC"):
        load_bank(path, mmap=True)
    with pytest.raises(InvalidInput):
        load_bank(path)


def test_round_trip_without_hash_check(tmp_path: Path):
    save_bank(tmp_path / "b.npz", make_bank(model_hash="cd" * 32))
    assert load_bank(tmp_path / "b.npz").model_hash == "cd" * 32


def test_file_has_no_pickle(tmp_path: Path):
    path = tmp_path / "bank.npz"
    save_bank(path, make_bank())
    with np.load(path, allow_pickle=False) as data:
        names = set(data.files)
        assert {"codes", "row_scales", "locations", "offsets", "basis", "coarse_basis", "R_m2c", "view_index",
                "inplane_deg", "boxes", "meta_json"} <= names
        for name in names:
            assert data[name].dtype != object
        json.loads(bytes(data["meta_json"]).decode())
    with zipfile.ZipFile(path) as archive:  # stored, not deflated: what lets load_bank map the rows
        assert {info.compress_type for info in archive.infolist()} == {zipfile.ZIP_STORED}


def test_atomic_write_leaves_no_temp_file(tmp_path: Path):
    path = tmp_path / "bank.npz"
    save_bank(path, make_bank(seed=1))
    save_bank(path, make_bank(seed=2))  # overwrite in place
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bank.npz"]
    assert_same_served_bank(load_bank(path), compact_bank(make_bank(seed=2)))


def test_failing_write_keeps_old_file(tmp_path: Path, monkeypatch):
    path = tmp_path / "bank.npz"
    old = make_bank(seed=3)
    save_bank(path, old)
    before = path.read_bytes()

    def broken_savez(fh, **arrays):
        fh.write(b"PK\x03\x04 half a zip")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", broken_savez)
    with pytest.raises(OSError, match="disk full"):
        save_bank(path, make_bank(seed=4))
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bank.npz"]
    assert_same_served_bank(load_bank(path), compact_bank(old))


def test_hash_mismatch(tmp_path: Path):
    path = tmp_path / "bank.npz"
    save_bank(path, make_bank())
    other = "ef" * 32
    with pytest.raises(BankMismatch) as info:
        load_bank(path, expected_model_hash=other)
    message = str(info.value)
    assert MODEL_HASH[:12] in message and other[:12] in message
    assert "tiny" in message and "rebuild" in message
    assert str(path) in message


def test_garbage_file(tmp_path: Path):
    path = tmp_path / "bank.npz"
    path.write_bytes(b"this is not a bank\x00\x01\x02" * 10)
    with pytest.raises(InvalidInput):
        load_bank(path)


def test_missing_file(tmp_path: Path):
    with pytest.raises(InvalidInput):
        load_bank(tmp_path / "absent.npz")


def test_truncated_bank_file(tmp_path: Path):
    path = tmp_path / "bank.npz"
    save_bank(path, make_bank())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InvalidInput):
        load_bank(path)


def test_empty_bank_file(tmp_path: Path):
    path = tmp_path / "bank.npz"
    path.write_bytes(b"")
    with pytest.raises(InvalidInput):
        load_bank(path)


def test_corrupted_member_in_bank_file(tmp_path: Path):
    path = tmp_path / "bank.npz"
    save_bank(path, make_bank())
    data = bytearray(path.read_bytes())
    start = data.index(b"\x93NUMPY") + 200  # inside the first array's payload
    data[start : start + 16] = bytes(16)
    path.write_bytes(bytes(data))
    with pytest.raises(InvalidInput):
        load_bank(path)


def test_npz_without_bank_arrays(tmp_path: Path):
    path = tmp_path / "other.npz"
    np.savez(path, x=np.arange(3))
    with pytest.raises(InvalidInput):
        load_bank(path)


def test_pickled_npz_is_refused(tmp_path: Path):
    path = tmp_path / "pickled.npz"
    bank = make_bank()
    arrays = {name: getattr(bank, name) for name in ("descriptors", "masks", "R_m2c", "view_index", "inplane_deg",
                                                     "boxes")}
    np.savez(path, meta_json=np.array([{"format_version": 1}], dtype=object), **arrays)
    with pytest.raises(InvalidInput):
        load_bank(path)
    save_bank(path, bank)
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files}
    np.savez(path, **dict(arrays, codes=np.array([{"codes": 1}], dtype=object)))
    with pytest.raises(InvalidInput):
        load_bank(path)


def test_wrong_format_version(tmp_path: Path):
    path = tmp_path / "bank.npz"
    save_bank(path, make_bank())
    with zipfile.ZipFile(path) as zf:
        contents = {name: zf.read(name) for name in zf.namelist()}
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files}
    meta = json.loads(bytes(arrays["meta_json"]).decode())
    meta["format_version"] = 99
    arrays["meta_json"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(path, **arrays)
    assert contents  # the original was a zip of .npy members
    with pytest.raises(InvalidInput, match="format 99 is not readable.*re-register"):
        load_bank(path)


def test_template_bank_checks_shapes():
    bank = make_bank()
    with pytest.raises(ShapeError):
        TemplateBank(bank.descriptors, bank.masks[:, :3], bank.R_m2c, bank.view_index, bank.inplane_deg, bank.boxes)
    with pytest.raises(ShapeError):
        TemplateBank(bank.descriptors, bank.masks, bank.R_m2c[:-1], bank.view_index, bank.inplane_deg, bank.boxes)
    with pytest.raises(ShapeError):
        TemplateBank(bank.descriptors, bank.masks, bank.R_m2c, bank.view_index, bank.inplane_deg, bank.boxes[:, :3])
