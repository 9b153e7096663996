"""facexfer.ict.fetch against a local HTTP server on 127.0.0.1 that serves ../shared/data/ict-facekit
the way the upstream repository does (plain .obj files, HTTP range requests)."""

import gzip
import hashlib
import http.server
import os
import re
import shutil
import threading

import numpy as np
import pytest

from facexfer import DownloadError, ict
from facexfer._ict_manifest import FILES
from facexfer.cli import main


class Repo(http.server.ThreadingHTTPServer):
    """Serves the shared ICT copy; records requests; can corrupt, refuse or cut files."""

    def __init__(self, root):
        super().__init__(("127.0.0.1", 0), Handler)
        self.root = root
        self.requests = []  # (path, Range header or None)
        self.corrupt, self.missing, self.cut, self.page, self.unsatisfiable = set(), set(), set(), set(), set()

    @property
    def url(self):
        return f"http://127.0.0.1:{self.server_address[1]}/"

    def body(self, rel):
        plain = self.root / rel
        if plain.is_file():
            return plain.read_bytes()
        packed = self.root / (rel + ".gz")
        return gzip.open(packed).read() if packed.is_file() else None


class Handler(http.server.BaseHTTPRequestHandler):
    def log_message(self, *args):
        pass

    def do_GET(self):
        repo = self.server
        rel = self.path.lstrip("/")
        repo.requests.append((rel, self.headers.get("Range")))
        data = None if rel in repo.missing else repo.body(rel)
        if data is None:
            self.send_error(404, "Not Found")
            return
        if rel in repo.corrupt:
            data = data[:-1] + bytes([data[-1] ^ 0xFF])
        if rel in repo.page:  # a proxy's or a host's page, served with 200 in place of the file
            page = b"<html><body>Sign in to continue</body></html>"
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(page)))
            self.end_headers()
            self.wfile.write(page)
            return
        if rel in repo.unsatisfiable and self.headers.get("Range"):
            self.send_error(416, "Range Not Satisfiable")
            return
        start = 0
        match = re.fullmatch(r"bytes=(\d+)-", self.headers.get("Range") or "")
        if match:
            start = int(match.group(1))
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        else:
            self.send_response(200)
        self.send_header("Content-Length", str(len(data) - start))
        self.end_headers()
        if rel in repo.cut:  # drop the connection half way
            repo.cut.discard(rel)
            self.wfile.write(data[start:start + (len(data) - start) // 2])
            self.wfile.flush()
            self.connection.close()
            return
        self.wfile.write(data[start:])


@pytest.fixture(scope="module")
def repo(ict_dir):
    server = Repo(ict_dir)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()


@pytest.fixture(scope="module")
def fetched(repo, tmp_path_factory):
    """One complete download (without identities) that other tests copy by hard links."""
    dest = tmp_path_factory.mktemp("ict")
    repo.requests.clear()
    folder = ict.fetch(dest, identities=False, base_url=repo.url)
    return dest, folder, list(repo.requests)


def linked_copy(src, dst):
    shutil.copytree(src, dst, copy_function=os.link)
    return dst


def fetch_with_fault(fetched, repo, tmp_path, rel, fault, match, part=None):
    """Fetch into a copy of the complete download without ``rel`` (and with ``part`` as its partial file), the
    server doing ``fault`` (the name of one of its sets) to it; the error must match. Returns the copy."""
    dest = linked_copy(fetched[0], tmp_path / "ict")
    (dest / rel).unlink()
    if part is not None:
        (dest / (rel + ".part")).write_bytes(part)
    getattr(repo, fault).add(rel)
    try:
        with pytest.raises(DownloadError, match=match):
            ict.fetch(dest, identities=False, base_url=repo.url)
    finally:
        getattr(repo, fault).discard(rel)
    return dest


NO_IDENTITIES = [rel for rel in FILES if not rel.split("/")[-1].startswith("identity")]


def test_fetch_gets_every_file_with_checksum(fetched, ict_dir):
    dest, folder, requests = fetched
    assert folder == dest / "FaceXModel"
    assert sorted(rel for rel, _ in requests) == sorted(NO_IDENTITIES) and len(NO_IDENTITIES) == 56
    for rel in NO_IDENTITIES:
        size, digest = FILES[rel]
        data = (dest / rel).read_bytes()
        assert len(data) == size and hashlib.sha256(data).hexdigest() == digest
    assert not list(dest.rglob("*.part"))
    a = ict.load_generic(folder, expressions=["jawOpen"])
    b = ict.load_generic(ict_dir, expressions=["jawOpen"])
    assert np.array_equal(a.neutral.V, b.neutral.V) and np.array_equal(a.expressions["jawOpen"], b.expressions["jawOpen"])
    assert ict.locate(dest) == folder


def test_cached_files_are_not_fetched_again(fetched, repo, tmp_path):
    dest = linked_copy(fetched[0], tmp_path / "ict")
    repo.requests.clear()
    ict.fetch(dest, identities=False, base_url=repo.url)
    assert repo.requests == []


def test_partial_file_resumes_with_a_range_request(fetched, repo, tmp_path):
    dest = linked_copy(fetched[0], tmp_path / "ict")
    rel = "FaceXModel/generic_neutral_mesh.obj"
    full = (dest / rel).read_bytes()
    (dest / rel).unlink()
    (dest / (rel + ".part")).write_bytes(full[:1000])
    repo.requests.clear()
    ict.fetch(dest, identities=False, base_url=repo.url)
    assert repo.requests == [(rel, "bytes=1000-")]
    assert (dest / rel).read_bytes() == full and not (dest / (rel + ".part")).exists()


def test_interrupted_download_keeps_part_and_resumes(fetched, repo, tmp_path):
    dest = linked_copy(fetched[0], tmp_path / "ict")
    rel = "FaceXModel/jawOpen.obj"
    full = (dest / rel).read_bytes()
    (dest / rel).unlink()
    repo.cut.add(rel)
    with pytest.raises(DownloadError, match=r"jawOpen\.obj: download failed .*; run again to resume"):
        ict.fetch(dest, identities=False, base_url=repo.url)
    part = (dest / (rel + ".part")).read_bytes()
    assert 0 < len(part) < len(full) and full.startswith(part)
    repo.requests.clear()
    ict.fetch(dest, identities=False, base_url=repo.url)
    assert repo.requests == [(rel, f"bytes={len(part)}-")] and (dest / rel).read_bytes() == full


def test_checksum_mismatch_is_named_and_deleted(fetched, repo, tmp_path):
    rel = "FaceXModel/eyeBlink_L.obj"
    dest = fetch_with_fault(fetched, repo, tmp_path, rel, "corrupt",
                            r"eyeBlink_L\.obj: downloaded \d+ bytes that do not match the pinned checksum")
    assert not (dest / rel).exists() and not (dest / (rel + ".part")).exists()


def test_http_error_is_named(fetched, repo, tmp_path):
    fetch_with_fault(fetched, repo, tmp_path, "LICENSE", "missing", r"LICENSE: server answered HTTP 404")


def test_unreachable_server(tmp_path):
    with pytest.raises(DownloadError, match=r"download failed"):
        ict.fetch(tmp_path, identities=False, base_url="http://127.0.0.1:9/", timeout=5)


def test_cli_fetch_with_identities(fetched, repo, tmp_path, capsys):
    dest = linked_copy(fetched[0], tmp_path / "ict")
    repo.requests.clear()
    assert main(["ict", "fetch", "-o", str(dest), "--base-url", repo.url]) == 0
    assert sorted(rel for rel, _ in repo.requests) == sorted(f"FaceXModel/identity{i:03d}.obj" for i in range(20))
    err = capsys.readouterr().err
    assert "fetch 57/76 FaceXModel/identity000.obj" in err or "FaceXModel/identity000.obj" in err
    assert ict.locate(dest, identities=True) == dest / "FaceXModel"


def test_a_page_in_place_of_the_file_is_refused_and_not_kept(fetched, repo, tmp_path):
    """A host's sign-in page served with 200: said to be something else, and not kept as a part to resume
    (the next run would have resumed after its bytes, and failed the checksum)."""
    rel = "FaceXModel/jawOpen.obj"
    dest = fetch_with_fault(fetched, repo, tmp_path, rel, "page",
                            r"jawOpen\.obj: the server answered with 45 bytes \(text/html\) where \d+ bytes of the "
                            r"file were expected; not the file: check --base-url")
    assert not (dest / (rel + ".part")).exists()
    ict.fetch(dest, identities=False, base_url=repo.url)  # the next run gets it whole
    assert (dest / rel).read_bytes() == (fetched[0] / rel).read_bytes()


def test_a_part_the_server_cannot_resume_is_deleted(fetched, repo, tmp_path):
    rel = "FaceXModel/jawOpen.obj"
    dest = fetch_with_fault(fetched, repo, tmp_path, rel, "unsatisfiable",
                            r"HTTP 416 to resuming at byte 100; the partial file is deleted", part=b"x" * 100)
    assert not (dest / (rel + ".part")).exists()


def test_a_place_that_cannot_be_written_is_said(fetched, repo, tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(DownloadError, match=r"afile/sub/FaceXModel: cannot be made to download into"):
        ict.fetch(tmp_path / "afile" / "sub", identities=False, base_url=repo.url)
    assert main(["ict", "fetch", "-o", str(tmp_path / "afile" / "sub"), "--base-url", repo.url]) == 1


def test_a_base_url_that_is_not_a_url_is_said(tmp_path):
    with pytest.raises(DownloadError, match=r"not a URL that can be fetched .*; check --base-url"):
        ict.fetch(tmp_path, identities=False, base_url="http://[::1")
