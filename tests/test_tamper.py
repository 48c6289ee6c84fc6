"""Tampered files: every part of a map.db or a model file that is changed, cut short or taken
from another file is refused with one line (an ``InputError``; exit 2 from the CLI), and
nothing is read from a file with pickle."""

from __future__ import annotations

import io
import itertools
import json
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest

from conftest import run_map

from slam.errors import InputError

REPO = Path(__file__).resolve().parents[1]
BALM_BAG = REPO.parent / "shared" / "data" / "real" / "balm_ouster" / "bag"


def one_line_refusal(call, *args) -> str:
    with pytest.raises(InputError) as caught:
        call(*args)
    message = str(caught.value)
    assert message and "\n" not in message
    return message


@pytest.fixture(scope="module")
def two_maps(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """map.db of 12 thinned real scans, and a second, different map (its keyframes twice over,
    written by write_database), for swapping parts between files."""
    from slam.database import open_database, write_database
    from slam.io import open_source, write_bag
    from slam.types import Scan

    root = tmp_path_factory.mktemp("tamper")
    scans = [
        Scan(s.index, s.stamp_ns, s.points[::4], s.intensity[::4])
        for s in itertools.islice(open_source(BALM_BAG), 12)
    ]
    write_bag(root / "bag", scans)
    result = run_map("build", str(root / "bag"), "--out", str(root / "out"), "--no-report", "--quiet")
    assert result.returncode == 0, result.stderr
    first = root / "out" / "map.db"

    database = open_database(first)
    doubled = open_database(first)
    for name in ("stamps_ns", "poses", "odometry_poses", "travel", "sessions", "scan_indices", "unsound_places"):
        setattr(doubled, name, np.concatenate([getattr(database, name)] * 2))
    doubled.stamps_ns = doubled.stamps_ns + np.repeat([0, 10**12], len(database))
    points = database.place_points
    doubled.place_points = np.concatenate([points, points])
    doubled.place_offsets = np.concatenate([database.place_offsets, database.place_offsets[1:] + len(points)])
    if database.place_intensity is not None:
        doubled.place_intensity = np.concatenate([database.place_intensity] * 2)
    for entry in doubled.recognizers.values():
        entry.descriptors = np.concatenate([entry.descriptors] * 2)
        if hasattr(entry, "keys"):
            entry.keys = np.concatenate([entry.keys] * 2)
        entry.index = None
    doubled.created_utc = ""
    second = root / "second.db"
    write_database(second, doubled)
    return first, second


def _members(path: Path) -> list[str]:
    with zipfile.ZipFile(path) as archive:
        return archive.namelist()


def _rewritten(path: Path, replace: dict[str, bytes | None], sign: bool = False) -> bytes:
    """The archive with members replaced (None: dropped), its comment kept, or re-signed with
    a digest of the new bytes (what someone rewriting a file on purpose would do)."""
    from slam.database import FORMAT, FORMAT_VERSION, _sha256

    buffer = io.BytesIO()
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(buffer, "w") as target:
        for name in source.namelist():
            content = replace.get(name, source.read(name))
            if content is not None:
                target.writestr(name, content)
        target.comment = source.comment if not sign else f"{FORMAT}/{FORMAT_VERSION} sha256:".encode() + b"0" * 64
    data = buffer.getvalue()
    if sign:
        import hashlib

        data = data[:-64] + hashlib.sha256(data[:-64]).hexdigest().encode()
        assert _sha256(io.BytesIO(data), len(data) - 64) == data[-64:].decode()
    return data


def _member_span(path: Path, name: str) -> tuple[int, int]:
    """Byte range of a member's stored data in the archive."""
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(name)
    with path.open("rb") as f:
        f.seek(info.header_offset + 26)
        name_length, extra_length = np.frombuffer(f.read(4), "<u2")
    start = info.header_offset + 30 + int(name_length) + int(extra_length)
    return start, start + info.compress_size


def test_every_member_of_map_db_changed_cut_or_swapped_is_refused(two_maps, tmp_path: Path) -> None:
    from slam.database import database_summary, open_database

    first, second = two_maps
    database_summary(first)  # both maps are valid as written
    database_summary(second)
    data = first.read_bytes()
    names = _members(first)
    assert "manifest.json" in names and len(names) > 10
    with zipfile.ZipFile(second) as other:
        foreign = {name: other.read(name) for name in other.namelist()}
    tampered = tmp_path / "map.db"
    refusals = []
    for name in names:
        start, end = _member_span(first, name)
        flipped = bytearray(data)
        flipped[(start + end) // 2] ^= 0x10
        cases = {
            "flipped": bytes(flipped),
            "truncated": _rewritten(first, {name: zipfile.ZipFile(first).read(name)[:-3]}),
            "dropped": _rewritten(first, {name: None}),
            "swapped": _rewritten(first, {name: foreign.get(name, b"")}),
        }
        for how, content in cases.items():
            if content == data:
                continue  # the other map's member is byte-identical (the same config, say)
            tampered.write_bytes(content)
            refusals.append(one_line_refusal(open_database, tampered))
    assert len(refusals) >= 3 * len(names)
    assert all("map.db" in message for message in refusals)

    for cut in (0, 4, 100, len(data) // 2, len(data) - 65, len(data) - 1):  # whole-file truncation
        tampered.write_bytes(data[:cut])
        one_line_refusal(open_database, tampered)
    trailer = bytearray(data)
    trailer[-1] = ord("0") if trailer[-1] != ord("0") else ord("1")  # the digest itself
    tampered.write_bytes(bytes(trailer))
    assert "hash" in one_line_refusal(open_database, tampered)
    tampered.write_bytes(data.replace(b"loopmap-map-db/1 sha256:", b"loopmap-map-db/9 sha256:"))
    assert "format 9" in one_line_refusal(open_database, tampered)


def test_map_db_rewritten_with_a_new_hash_from_parts_of_another_is_refused(two_maps, tmp_path: Path) -> None:
    """A new digest makes the hash check pass: the arrays must then still fit together."""
    from slam.database import open_database

    first, second = two_maps
    with zipfile.ZipFile(second) as other:
        foreign = {name: other.read(name) for name in other.namelist()}
    tampered = tmp_path / "resigned.db"
    tampered.write_bytes(_rewritten(first, {}, sign=True))
    open_database(tampered)  # re-signing alone changes nothing that matters
    swapped = [n for n in _members(first) if n.endswith(".npy") and not n.endswith("faiss.npy")
               and "/state/" not in n and foreign.get(n) != zipfile.ZipFile(first).read(n)]
    assert any(n.startswith("keyframes/") for n in swapped) and any(n.startswith("places/") for n in swapped)
    for name in swapped:
        tampered.write_bytes(_rewritten(first, {name: foreign[name]}, sign=True))
        message = one_line_refusal(open_database, tampered)
        assert "inconsistent" in message or "faiss" in message
    manifest = json.loads(zipfile.ZipFile(first).read("manifest.json"))
    for change in ({"keyframes": -1}, {"keyframes": "many"}, {"recognizers": {}}, {"members": ["nope.npy"]}):
        tampered.write_bytes(_rewritten(first, {"manifest.json": json.dumps({**manifest, **change}).encode()}, sign=True))
        one_line_refusal(open_database, tampered)
    tampered.write_bytes(_rewritten(first, {"manifest.json": b"[1, 2]"}, sign=True))
    one_line_refusal(open_database, tampered)


def test_map_db_info_and_relocalize_exit_2_with_one_line_on_a_tampered_map(two_maps, tmp_path: Path) -> None:
    first, _ = two_maps
    data = bytearray(first.read_bytes())
    data[len(data) // 3] ^= 0x01
    tampered = tmp_path / "map.db"
    tampered.write_bytes(bytes(data))
    for arguments in (
        ["db", "info", str(tampered)],
        ["relocalize", str(tampered), str(BALM_BAG), "--out", str(tmp_path / "r"), "--quiet", "--no-report", "--stop", "2"],
    ):
        result = run_map(*arguments)
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2 and len(lines) == 1 and lines[0].startswith("error:"), result.stderr
        assert "hash does not match" in lines[0]


# -- model files -------------------------------------------------------------------------------

def _model(tmp_path: Path, name: str, scale: float):
    from descriptors.learned.model_file import ModelData, save_model

    weights = {
        "encoder.weight": (np.arange(24, dtype=np.float32).reshape(4, 6) * scale),
        "encoder.bias": np.full(4, scale, np.float32),
        "head": np.linspace(0, scale, 8, dtype=np.float32),
    }
    return save_model(tmp_path / f"{name}.safetensors", ModelData("toy", {"width": 4, "scale": scale}, weights, {"epochs": 3, "loss": [1.0, 0.5]}))


def _safetensors_header(data: bytes) -> tuple[dict, int]:
    length = int.from_bytes(data[:8], "little")
    return json.loads(data[8 : 8 + length]), 8 + length


def test_every_part_of_a_model_file_changed_cut_or_swapped_is_refused(tmp_path: Path) -> None:
    from safetensors.numpy import load_file, save_file

    from descriptors.learned.model_file import load_model

    path, sidecar = _model(tmp_path, "a", 1.0)
    other, other_sidecar = _model(tmp_path / "b", "b", 2.0)
    load_model(path)  # as written: fine
    data = path.read_bytes()
    header, body = _safetensors_header(data)
    tampered = tmp_path / "t.safetensors"
    refusals = []
    # Each tensor's bytes, flipped; each tensor taken from the other model, the header kept.
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        start, end = (body + offset for offset in entry["data_offsets"])
        flipped = bytearray(data)
        flipped[(start + end) // 2] ^= 0x40
        tampered.write_bytes(bytes(flipped))
        refusals.append(one_line_refusal(load_model, tampered))
        weights = load_file(str(path))
        weights[name] = load_file(str(other))[name]
        save_file(weights, str(tampered), metadata=header["__metadata__"])
        refusals.append(one_line_refusal(load_model, tampered))
    # The header's method, hyper-parameters and digests, each changed.
    loopmap = json.loads(header["__metadata__"]["loopmap"])
    for key, value in (("method", "iscat"), ("hyper", {"width": 5, "scale": 1.0}), ("sha256", "0" * 64),
                       ("format", "loopmap-learned-recognizer/1"), ("training_sha256", "0" * 64)):
        save_file(load_file(str(path)), str(tampered), metadata={"loopmap": json.dumps({**loopmap, key: value})})
        tampered.with_suffix(".json").write_bytes(sidecar.read_bytes())
        refusals.append(one_line_refusal(load_model, tampered))
    tampered.with_suffix(".json").unlink()
    for cut in (0, 7, 8 + 10, body, len(data) - 1):
        tampered.write_bytes(data[:cut])
        refusals.append(one_line_refusal(load_model, tampered))
    # The JSON beside it: another model's, edited, or not JSON.
    tampered.write_bytes(data)
    load_model(tampered)  # the weights file alone is enough
    record = json.loads(sidecar.read_text())
    for text in (other_sidecar.read_text(), json.dumps({**record, "training": {"epochs": 30}}), "{", "[]"):
        tampered.with_suffix(".json").write_text(text)
        refusals.append(one_line_refusal(load_model, tampered))
    assert len(refusals) == 2 * 3 + 5 + 5 + 4
    assert sum("hash" in message or "belongs" in message for message in refusals) >= 10


def test_no_file_is_read_with_pickle() -> None:
    """pickle runs code from the bytes it reads: no loader of files may use it.  The two
    in-memory channels between processes of one run (shared_ring, odometry_process) may."""
    allowed = {"slam/shared_ring.py", "slam/odometry_process.py"}
    loaders = re.compile(r"pickle\.loads?\(|allow_pickle\s*=\s*True|torch\.load\(|joblib\.load|dill\.load|"
                         r"np\.load\((?![^)]*allow_pickle\s*=\s*False)")
    found = []
    for folder in ("slam", "descriptors", "pipelines"):
        for path in sorted((REPO / folder).rglob("*.py")):
            relative = path.relative_to(REPO).as_posix()
            for number, line in enumerate(path.read_text().splitlines(), 1):
                if loaders.search(line) and relative not in allowed and not line.lstrip().startswith("#"):
                    found.append(f"{relative}:{number}: {line.strip()}")
    assert not found, found
