"""fanav_trl.publish: the dataset fingerprint and the published-actor record a later sitting reuses."""

from __future__ import annotations

import doctest
import shutil

import pytest
from conftest import write_micro_dataset

import fanav_trl.publish as publish


def test_doctest():
    assert doctest.testmod(publish).failed == 0


def test_dataset_fingerprint_follows_the_rows_not_the_folder(tmp_path):
    a = tmp_path / "a"
    write_micro_dataset(a)
    b = tmp_path / "elsewhere" / "b"
    shutil.copytree(a, b)
    (b / "metadata.json").write_text((b / "metadata.json").read_text().replace("{", "{\"note\": 1, ", 1))
    assert publish.dataset_fingerprint(a) == publish.dataset_fingerprint(b)  # same rows: same fingerprint
    assert len(publish.dataset_fingerprint(a)) == 40
    one = sorted(b.rglob("*.memmap"))[0]
    raw = bytearray(one.read_bytes())
    raw[0] ^= 1
    one.write_bytes(bytes(raw))
    assert publish.dataset_fingerprint(a) != publish.dataset_fingerprint(b)  # one flipped bit in one row
    with pytest.raises(FileNotFoundError, match="not a dataset folder"):
        publish.dataset_fingerprint(tmp_path / "elsewhere" / "nothing")
