"""Tests of floodrl.geo.download against a loopback HTTP server (127.0.0.1 only, no internet)."""

from __future__ import annotations

import hashlib
import re
import time
import zipfile
from pathlib import Path

import pytest

from floodrl.geo.download import DownloadError, download, safe_extract_zip, sha256_file

from .loopback import (
    HGT,
    OBSERVED_EVENT,
    OBSERVED_EVENT_SHA,
    PRODUCT,
    Server,
    free_port,
    needs_shared,
    official_zip_bytes,
    server_fixture,
    shared_bytes,
)

FAST = {"retries": 3, "backoff_s": 0.01, "timeout_s": 5.0, "progress": False}


server = server_fixture(Server)


@pytest.fixture(scope="module")
def hgt_bytes() -> bytes:
    return shared_bytes(HGT)


# --- download -------------------------------------------------------------------------------


@needs_shared
def test_fresh_download_verifies_sha(server: Server, hgt_bytes: bytes, tmp_path: Path) -> None:
    server.files["/dem/N50E007.hgt"] = hgt_bytes
    sha = hashlib.sha256(hgt_bytes).hexdigest()
    dest = tmp_path / "dem" / "N50E007.hgt"
    assert download(server.url("/dem/N50E007.hgt"), dest, sha256=sha.upper(), **FAST) == dest
    assert dest.read_bytes() == hgt_bytes
    assert sha256_file(dest) == sha
    assert not dest.with_suffix(".hgt.part").exists()
    assert len(server.gets("/dem/N50E007.hgt")) == 1
    assert "Range" not in server.gets("/dem/N50E007.hgt")[0]


@needs_shared
def test_cache_hit_makes_no_request(server: Server, hgt_bytes: bytes, tmp_path: Path) -> None:
    server.files["/f.hgt"] = hgt_bytes
    sha = hashlib.sha256(hgt_bytes).hexdigest()
    dest = tmp_path / "N50E007.hgt"
    download(server.url("/f.hgt"), dest, sha256=sha, **FAST)
    before = len(server.requests)
    download(server.url("/f.hgt"), dest, sha256=sha, **FAST)
    download(server.url("/f.hgt"), dest, **FAST)  # no checksum: existence is enough
    assert len(server.requests) == before


def test_stale_cache_is_downloaded_again(server: Server, tmp_path: Path) -> None:
    body = b"fresh bytes" * 100
    server.files["/x.bin"] = body
    dest = tmp_path / "x.bin"
    dest.write_bytes(b"corrupt")
    download(server.url("/x.bin"), dest, sha256=hashlib.sha256(body).hexdigest(), **FAST)
    assert dest.read_bytes() == body
    assert len(server.gets("/x.bin")) == 1


@needs_shared
def test_resume_after_dropped_connection(server: Server, hgt_bytes: bytes,
                                         tmp_path: Path) -> None:
    server.files["/dem/N50E007.hgt"] = hgt_bytes
    server.drop_after["/dem/N50E007.hgt"] = 1_000_000
    dest = tmp_path / "N50E007.hgt"
    download(server.url("/dem/N50E007.hgt"), dest,
             sha256=hashlib.sha256(hgt_bytes).hexdigest(), **FAST)
    assert dest.read_bytes() == hgt_bytes
    first, second = server.gets("/dem/N50E007.hgt")
    assert "Range" not in first
    match = re.fullmatch(r"bytes=(\d+)-", second["Range"])
    assert match and 900_000 < int(match.group(1)) <= 1_000_000


def test_resume_of_a_part_file_left_by_an_earlier_run(server: Server, tmp_path: Path) -> None:
    body = bytes(range(256)) * 400
    server.files["/a.bin"] = body
    dest = tmp_path / "a.bin"
    dest.with_suffix(".bin.part").write_bytes(body[:30_000])
    download(server.url("/a.bin"), dest, sha256=hashlib.sha256(body).hexdigest(), **FAST)
    assert dest.read_bytes() == body
    assert server.gets("/a.bin")[0]["Range"] == "bytes=30000-"


def test_complete_part_file_answered_416_is_kept(server: Server, tmp_path: Path) -> None:
    body = b"0123456789" * 50
    server.files["/c.bin"] = body
    dest = tmp_path / "c.bin"
    dest.with_suffix(".bin.part").write_bytes(body)
    download(server.url("/c.bin"), dest, sha256=hashlib.sha256(body).hexdigest(), **FAST)
    assert dest.read_bytes() == body


def test_retry_after_503(server: Server, tmp_path: Path) -> None:
    body = b"payload" * 1000
    server.files["/r.bin"] = body
    server.fail_503["/r.bin"] = 2
    dest = tmp_path / "r.bin"
    download(server.url("/r.bin"), dest, **FAST)
    assert dest.read_bytes() == body
    assert len(server.gets("/r.bin")) == 3


def test_persistent_503_gives_up_with_one_line(server: Server, tmp_path: Path) -> None:
    server.files["/r.bin"] = b"x"
    server.fail_503["/r.bin"] = 100
    with pytest.raises(DownloadError) as info:
        download(server.url("/r.bin"), tmp_path / "r.bin", retries=2, backoff_s=0.01,
                 timeout_s=5, progress=False)
    message = str(info.value)
    assert "\n" not in message and "503" in message and "after 3 tries" in message
    assert message.startswith(server.url("/r.bin"))
    assert len(server.gets("/r.bin")) == 3


def test_404_is_not_retried(server: Server, tmp_path: Path) -> None:
    with pytest.raises(DownloadError, match="HTTP 404") as info:
        download(server.url("/missing.zip"), tmp_path / "m.zip", **FAST)
    assert info.value.status_code == 404
    assert len(server.gets("/missing.zip")) == 1
    assert not (tmp_path / "m.zip").exists()


def test_checksum_mismatch(server: Server, tmp_path: Path) -> None:
    server.files["/z.bin"] = b"not what you pinned"
    dest = tmp_path / "z.bin"
    wrong = "0" * 64
    with pytest.raises(DownloadError) as info:
        download(server.url("/z.bin"), dest, sha256=wrong, **FAST)
    message = str(info.value)
    got = hashlib.sha256(b"not what you pinned").hexdigest()
    assert message == f"{server.url('/z.bin')}: checksum mismatch: expected {wrong}, got {got}"
    assert not dest.exists()
    assert not dest.with_suffix(".bin.part").exists()


def test_unreachable_port_fails_fast(tmp_path: Path) -> None:
    url = f"http://127.0.0.1:{free_port()}/EMSR517.zip"
    started = time.monotonic()
    with pytest.raises(DownloadError) as info:
        download(url, tmp_path / "x.zip", retries=1, backoff_s=0.01, timeout_s=2,
                 progress=False)
    assert time.monotonic() - started < 5
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{url}: cannot connect (offline?) after 2 tries: ")
    assert "refused" in message.lower()
    assert not (tmp_path / "x.zip").exists()


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="retries"):
        download("http://127.0.0.1:1/x", Path("x"), retries=-1)


# --- safe_extract_zip -----------------------------------------------------------------------


def _zip(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(zipfile.ZipInfo(name), data)
    return path


@pytest.mark.parametrize("evil", ["../evil.txt", "sub/../../evil.txt", "/tmp/evil.txt",
                                  "C:/evil.txt", "..\\evil.txt"])
def test_escaping_member_is_refused(tmp_path: Path, evil: str) -> None:
    archive = _zip(tmp_path / "bad_vector.zip", {"good.json": b"{}", evil: b"pwned"})
    dest = tmp_path / "out" / "product"
    with pytest.raises(DownloadError) as info:
        safe_extract_zip(archive, dest)
    message = str(info.value)
    assert "\n" not in message and str(archive) in message and repr(evil) in message
    assert not dest.exists()
    assert not (tmp_path / "evil.txt").exists() and not (tmp_path / "out" / "evil.txt").exists()
    assert list((tmp_path / "out").iterdir()) == []  # no temp folder left behind


def test_symlink_member_is_refused(tmp_path: Path) -> None:
    info = zipfile.ZipInfo("link.json")
    info.external_attr = (0o120777 << 16)
    archive = tmp_path / "link.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("ok.json", b"{}")
        zf.writestr(info, "/etc/passwd")
    with pytest.raises(DownloadError, match="symbolic link"):
        safe_extract_zip(archive, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_not_a_zip(tmp_path: Path) -> None:
    bad = tmp_path / "truncated_vector.zip"
    bad.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(DownloadError, match="not a readable zip"):
        safe_extract_zip(bad, tmp_path / "out")


def test_extract_replaces_existing_folder(tmp_path: Path) -> None:
    dest = tmp_path / "product"
    dest.mkdir()
    (dest / "stale.json").write_text("old")
    files = safe_extract_zip(_zip(tmp_path / "p.zip", {"a/b.json": b"1", "c.json": b"2"}), dest)
    assert files == [dest / "a" / "b.json", dest / "c.json"]
    assert sorted(p.name for p in dest.rglob("*") if p.is_file()) == ["b.json", "c.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.zip", "product"]


@needs_shared
def test_member_sha256_of_the_real_package(tmp_path: Path) -> None:
    archive = tmp_path / f"{PRODUCT}_vector.zip"
    archive.write_bytes(official_zip_bytes())
    dest = tmp_path / PRODUCT
    files = safe_extract_zip(archive, dest, member_sha256={OBSERVED_EVENT: OBSERVED_EVENT_SHA})
    assert dest / OBSERVED_EVENT in files and len(files) == 8
    assert sha256_file(dest / OBSERVED_EVENT) == OBSERVED_EVENT_SHA

    other = tmp_path / "again"
    with pytest.raises(DownloadError) as info:
        safe_extract_zip(archive, other, member_sha256={OBSERVED_EVENT: "f" * 64})
    message = str(info.value)
    assert "\n" not in message and OBSERVED_EVENT in message and "checksum mismatch" in message
    assert not other.exists()
