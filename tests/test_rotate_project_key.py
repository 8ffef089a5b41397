"""scripts/rotate_project_key.py: every shipped record is re-signed by the new key with its digest
unchanged, the new public key replaces the old, and nothing is written when one record does not
verify under the current key."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest

from safety_filter.trust.certificate import check_integrity
from safety_filter.trust.signing import PROJECT_PUBLIC_KEY, generate_keypair, key_id, load_public_key

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "safety_filter" / "certificates"


def _script():
    spec = importlib.util.spec_from_file_location("rotate_project_key",
                                                  ROOT / "scripts" / "rotate_project_key.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _copy_tree(tmp_path: Path) -> tuple[Path, Path]:
    records = tmp_path / "certificates"
    shutil.copytree(SHIPPED, records)
    keys = tmp_path / "keys"
    keys.mkdir()
    pub = keys / "hjr-project.pub.pem"
    shutil.copyfile(PROJECT_PUBLIC_KEY, pub)
    return records, pub


def test_rotation_resigns_every_record_and_keeps_its_digest(tmp_path):
    records, pub = _copy_tree(tmp_path)
    old_id = key_id(load_public_key(pub))
    before = {p.name: json.loads(p.read_text()) for p in records.glob("*.json")}
    assert before, "no shipped records to rotate"
    new_key = tmp_path / "new.pem"
    _script().rotate(new_key, records, pub)
    new_id = key_id(load_public_key(pub))
    assert new_id != old_id
    assert (pub.parent / "retired" / f"{old_id}.pub.pem").read_bytes() == \
        PROJECT_PUBLIC_KEY.read_bytes()
    for name, was in before.items():
        now = json.loads((records / name).read_text())
        assert now["integrity"] == was["integrity"]
        assert {k: v for k, v in now.items() if k != "signature"} == \
            {k: v for k, v in was.items() if k != "signature"}
        assert now["signature"]["key_id"] == new_id
        check_integrity(now, name, public_key=pub)  # verifies under the new key
        with pytest.raises(ValueError, match="signed by key"):
            check_integrity(now, name, public_key=pub.parent / "retired" / f"{old_id}.pub.pem")


def test_rotation_refuses_and_writes_nothing_when_a_record_does_not_verify(tmp_path):
    records, pub = _copy_tree(tmp_path)
    other, _ = generate_keypair(tmp_path / "other.pem")
    victim = sorted(records.glob("*.json"))[-1]
    raw = json.loads(victim.read_text())
    from safety_filter.trust.certificate import seal

    victim.write_text(json.dumps(seal(raw, other)))  # signed by a key the project never had
    snapshot = {p.name: p.read_bytes() for p in records.glob("*.json")}
    pub_before = pub.read_bytes()
    with pytest.raises(ValueError, match="signed by key"):
        _script().rotate(tmp_path / "new.pem", records, pub)
    assert {p.name: p.read_bytes() for p in records.glob("*.json")} == snapshot
    assert pub.read_bytes() == pub_before
    assert not (pub.parent / "retired").exists()


def test_dry_run_writes_nothing(tmp_path):
    records, pub = _copy_tree(tmp_path)
    snapshot = {p.name: p.read_bytes() for p in records.glob("*.json")}
    lines = _script().rotate(tmp_path / "new.pem", records, pub, dry_run=True)
    assert "dry run" in lines[-1]
    assert not (tmp_path / "new.pem").exists()
    assert {p.name: p.read_bytes() for p in records.glob("*.json")} == snapshot
