"""Loopback servers for the acquisition tests: an image host with every fault, and fakes of the prompt
sources' APIs built from their documented contracts (clip-retrieval's back end, Openverse, the MediaWiki
Action API of Wikimedia Commons; see tests/acquire/test_sources.py for the documentation each follows)."""

from __future__ import annotations

import io
import json
import ssl
import threading
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qsl, urlsplit

import numpy as np
from PIL import Image


def image_bytes(fmt: str, mode: str = "RGB", size: tuple[int, int] = (96, 80), seed: int = 0, **save: Any) -> bytes:
    rng = np.random.default_rng(seed)
    arr = rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
    arr[: size[1] // 2, : size[0] // 2] = (250, 20, 20)  # structure, so perceptual hashes differ by seed
    im = Image.fromarray(arr).convert(mode)
    buf = io.BytesIO()
    im.save(buf, format=fmt, **save)
    return buf.getvalue()


def bomb_png() -> bytes:
    buf = io.BytesIO()
    Image.new("L", (12000, 12000), 0).save(buf, format="PNG", optimize=True)  # 144 Mpx, a few hundred kB
    return buf.getvalue()


def exif_rotated_jpeg() -> bytes:
    im = Image.fromarray(np.full((80, 120, 3), 128, np.uint8))
    exif = im.getexif()
    exif[0x0112] = 6  # orientation: rotate 90 degrees clockwise to display
    buf = io.BytesIO()
    im.save(buf, format="JPEG", exif=exif.tobytes())
    return buf.getvalue()


class Host:
    """Routes -> (status, headers, body) or special behaviours; counts hits per path."""

    def __init__(self) -> None:
        self.hits: Counter[str] = Counter()
        self.host_headers: list[str] = []
        self.lock = threading.Lock()
        a = image_bytes("JPEG", seed=1)
        self.files: dict[str, tuple[str, bytes]] = {
            "/a.jpg": ("image/jpeg", a),
            "/b.png": ("image/png", image_bytes("PNG", seed=2)),
            "/c.webp": ("image/webp", image_bytes("WEBP", seed=3)),
            "/d.gif": ("image/gif", image_bytes("GIF", "P", seed=4)),
            "/cmyk.jpg": ("image/jpeg", image_bytes("JPEG", "CMYK", seed=5)),
            "/gray.png": ("image/png", image_bytes("PNG", "L", seed=6)),
            "/rgba.png": ("image/png", image_bytes("PNG", "RGBA", seed=7)),
            "/palette.png": ("image/png", image_bytes("PNG", "P", seed=8)),
            "/exif.jpg": ("image/jpeg", exif_rotated_jpeg()),
            "/copy-of-a.jpg": ("image/jpeg", a),  # a duplicate under another URL
            "/small.jpg": ("image/jpeg", image_bytes("JPEG", size=(20, 20), seed=9)),
            "/bomb.png": ("image/png", bomb_png()),
            "/truncated.jpg": ("image/jpeg", image_bytes("JPEG", size=(200, 200), seed=10)[:900]),
            "/page.html": ("text/html", b"<html>not an image</html>"),
            "/fake.jpg": ("image/jpeg", b"GIF? no: plain text pretending to be a JPEG"),
        }

    def hit(self, path: str) -> int:
        with self.lock:
            self.hits[path] += 1
            return self.hits[path]


def make_handler(host: Host, redirect_target: str = "") -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args: Any) -> None:  # quiet
            pass

        def send(self, code: int, body: bytes = b"", ctype: str = "text/plain", **headers: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            for k, v in headers.items():
                self.send_header(k.replace("_", "-"), v)
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:
            p = self.path.split("?")[0]
            host.host_headers.append(self.headers.get("Host", ""))
            n = host.hit(p)
            if p in host.files:
                ctype, body = host.files[p]
                self.send(200, body, ctype)
            elif p == "/noai.jpg":
                self.send(200, host.files["/a.jpg"][1], "image/jpeg", X_Robots_Tag="noai, noimageai")
            elif p == "/flaky.png":  # 503 twice, then the image
                if n <= 2:
                    self.send(503, b"busy")
                else:
                    self.send(200, image_bytes("PNG", seed=11), "image/png")
            elif p == "/limited.jpg":  # 429 with Retry-After, then the image
                if n == 1:
                    self.send(429, b"slow down", Retry_After="1")
                else:
                    self.send(200, image_bytes("JPEG", seed=12), "image/jpeg")
            elif p == "/always500.jpg":
                self.send(500, b"broken")
            elif p == "/stall.jpg":  # headers, then nothing
                self.send_response(200)
                self.send_header("Content-Type", "image/jpeg")
                self.send_header("Content-Length", "100000")
                self.end_headers()
                self.wfile.flush()
                time.sleep(8)
            elif p == "/endless.jpg":  # an endless body, no length
                self.send_response(200)
                self.send_header("Content-Type", "image/jpeg")
                self.end_headers()
                try:
                    while True:
                        self.wfile.write(b"\xff" * 65536)
                except (BrokenPipeError, ConnectionResetError):
                    pass
            elif p == "/to-private":
                self.send(302, Location=f"{redirect_target}/secret.jpg")
            elif p == "/to-metadata":
                self.send(302, Location="http://169.254.169.254/latest/meta-data/")
            elif p == "/loop1":
                self.send(302, Location="/loop2")
            elif p == "/loop2":
                self.send(302, Location="/loop1")
            elif p == "/hop":
                self.send(302, Location="/a.jpg")
            else:
                self.send(404, b"no")

    return Handler


@contextmanager
def serve(handler: type[BaseHTTPRequestHandler], tls: ssl.SSLContext | None = None) -> Iterator[str]:
    """Serve ``handler`` on a free loopback port (over TLS with ``tls``); yields the base URL."""
    srv = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    if tls is not None:
        srv.socket = tls.wrap_socket(srv.socket, server_side=True)
    srv.daemon_threads = True
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    try:
        yield f"{'https' if tls else 'http'}://127.0.0.1:{srv.server_address[1]}"
    finally:
        srv.shutdown()
        srv.server_close()


class Knn:
    """A fake clip-retrieval back end: POST /knn-service (any path) records the requests and fails with 503
    the first ``fail`` times; GET /indices-list answers the list of ``indices``."""

    def __init__(self, urls: list[str], fail: int = 0, garbage: bool = False,
                 indices: tuple[str, ...] = ("laion5B-L-14",)) -> None:  # fmt: skip
        self.urls, self.fail, self.garbage, self.indices = urls, fail, garbage, list(indices)
        self.requests: list[dict[str, Any]] = []
        self.gets: list[str] = []

    def handler(self) -> type[BaseHTTPRequestHandler]:
        knn = self

        class H(BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:
                pass

            def do_GET(self) -> None:
                knn.gets.append(self.path)
                out, code = (json.dumps(knn.indices).encode(), 200) if self.path == "/indices-list" else (b"no", 404)
                self.send_response(code)
                self.send_header("Content-Length", str(len(out)))
                self.end_headers()
                self.wfile.write(out)

            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                knn.requests.append(body)
                if len(knn.requests) <= knn.fail or knn.garbage:
                    out, code = (b"<html>maintenance</html>", 200) if knn.garbage else (b"down", 503)
                else:
                    res = [
                        {"url": u, "caption": f"a chair {i}", "similarity": 0.3, "id": i}
                        for i, u in enumerate(knn.urls)
                    ]
                    out, code = json.dumps(res[: body["num_images"]]).encode(), 200
                self.send_response(code)
                self.send_header("Content-Length", str(len(out)))
                self.end_headers()
                self.wfile.write(out)

        return H


@dataclass(frozen=True)
class Reply:
    """One scripted answer: a status, headers and a body (bytes as they are, anything else as JSON)."""

    status: int = 200
    body: Any = b""
    headers: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Seen:
    """One request a fake API received, with the monotonic time it arrived and its JSON body."""

    method: str
    path: str
    query: dict[str, str]
    headers: dict[str, str]
    at: float
    body: Any = None


class FakeApi:
    """A loopback JSON API: records every request; serves the scripted ``faults`` first (one a request),
    then what :meth:`answer` says."""

    def __init__(self, faults: list[Reply] | None = None) -> None:
        self.faults = list(faults or [])
        self.requests: list[Seen] = []
        self.lock = threading.Lock()

    def answer(self, req: Seen) -> Reply:
        raise NotImplementedError

    def handler(self) -> type[BaseHTTPRequestHandler]:
        api = self

        class H(BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:
                pass

            def do_GET(self) -> None:
                self.handle_one("GET")

            def do_POST(self) -> None:
                self.handle_one("POST")

            def handle_one(self, method: str) -> None:
                parts = urlsplit(self.path)
                length = int(self.headers.get("Content-Length") or 0)
                body = json.loads(self.rfile.read(length)) if length else None
                req = Seen(method, parts.path, dict(parse_qsl(parts.query, keep_blank_values=True)),
                           {k.lower(): v for k, v in self.headers.items()}, time.monotonic(), body)  # fmt: skip
                with api.lock:
                    api.requests.append(req)
                    fault = api.faults.pop(0) if api.faults else None
                rep = fault or api.answer(req)
                data = rep.body if isinstance(rep.body, bytes) else json.dumps(rep.body).encode()
                self.send_response(rep.status)
                ctype = "application/json" if not isinstance(rep.body, bytes) else "text/html"
                self.send_header("Content-Type", rep.headers.get("Content-Type", ctype))
                self.send_header("Content-Length", str(len(data)))
                for k, v in rep.headers.items():
                    if k != "Content-Type":
                        self.send_header(k, v)
                self.end_headers()
                self.wfile.write(data)

        return H


class Files(FakeApi):
    """Static files by path, ``{path: (content type, bytes)}``; any other path is a 404."""

    def __init__(self, files: dict[str, tuple[str, bytes]]) -> None:
        super().__init__()
        self.files = files

    def answer(self, req: Seen) -> Reply:
        if req.path not in self.files:
            return Reply(404, b"")
        ctype, body = self.files[req.path]
        return Reply(200, body, {"Content-Type": ctype})


def openverse_result(i: int, license: str = "by-sa", version: str | None = "4.0", **over: Any) -> dict[str, Any]:
    """An Openverse image result as the API returns it (fields of its ``Image`` schema)."""
    rec: dict[str, Any] = {
        "id": f"00000000-0000-0000-0000-{i:012d}",
        "title": f"Chair {i}",
        "indexed_on": "2024-01-01T00:00:00Z",
        "foreign_landing_url": f"https://www.flickr.com/photos/ada/{i}",
        "url": f"https://live.staticflickr.com/{i}/chair_{i}.jpg",
        "creator": "Ada",
        "creator_url": "https://www.flickr.com/photos/ada",
        "license": license,
        "license_version": version,
        "license_url": f"https://creativecommons.org/licenses/{license}/{version}/",
        "provider": "flickr",
        "source": "flickr",
        "category": "photograph",
        "filesize": None,
        "filetype": "jpg",
        "tags": [{"name": "chair"}],
        "attribution": f'"Chair {i}" by Ada is licensed under CC {license.upper()} {version}.',
        "fields_matched": ["title"],
        "mature": False,
        "height": 480,
        "width": 640,
        "thumbnail": f"https://api.openverse.org/v1/images/{i}/thumb/",
        "detail_url": f"https://api.openverse.org/v1/images/{i}/",
        "related_url": f"https://api.openverse.org/v1/images/{i}/related/",
    }
    rec.update(over)
    return rec


class Openverse(FakeApi):
    """Openverse's ``GET /v1/images/`` for an anonymous client: ``q``, ``page`` (from 1), ``page_size``
    (default 20; more than 20 is refused with 401), ``license_type`` (``commercial`` drops the NC licences,
    ``modification`` the ND ones); at most 240 results a query (``page_count`` capped); a page past
    ``page_count`` is refused with 400."""

    def __init__(self, results: list[dict[str, Any]], faults: list[Reply] | None = None) -> None:
        super().__init__(faults)
        self.results = results

    def answer(self, req: Seen) -> Reply:
        page_size = int(req.query.get("page_size", "20"))
        page = int(req.query.get("page", "1"))
        if page_size > 20:
            return Reply(401, {"detail": "Authentication credentials were not provided."})
        rows = self.results
        for kind in req.query.get("license_type", "").split(","):
            if kind == "commercial":
                rows = [r for r in rows if "nc" not in r["license"]]
            elif kind == "modification":
                rows = [r for r in rows if "nd" not in r["license"]]
        visible = rows[:240]
        page_count = -(-len(visible) // page_size)
        if page > max(page_count, 1):
            return Reply(400, {"detail": "Invalid page."})
        return Reply(200, {"result_count": len(rows), "page_count": page_count, "page_size": page_size, "page": page,
                           "results": visible[(page - 1) * page_size : page * page_size]})  # fmt: skip


def commons_file(i: int, licence: str = "CC BY-SA 4.0", artist: str | None = "Ada") -> dict[str, Any]:
    """A Commons file page as ``prop=imageinfo&iiprop=url|extmetadata`` returns it (formatversion 2)."""
    meta: dict[str, Any] = {"LicenseShortName": {"value": licence, "source": "commons-desc-page"}}
    if artist is not None:
        meta["Artist"] = {"value": f'<a href="//commons.wikimedia.org/wiki/User:{artist}">{artist}</a>'}
    return {
        "pageid": 1000 + i,
        "ns": 6,
        "title": f"File:Chair {i}.jpg",
        "imagerepository": "local",
        "imageinfo": [{"url": f"https://upload.wikimedia.org/wikipedia/commons/a/a{i}/Chair_{i}.jpg",
                       "descriptionurl": f"https://commons.wikimedia.org/wiki/File:Chair_{i}.jpg",
                       "extmetadata": meta}],
    }  # fmt: skip


class Commons(FakeApi):
    """The MediaWiki Action API of Commons: ``generator=search`` (``gsrlimit``, ``gsroffset``) with
    ``prop=imageinfo``, continued by ``{"continue": {"gsroffset": N, "continue": "gsroffset||"}}`` until the
    last batch; ``list=search&srinfo=totalhits`` (the probe). Pages come as a list (formatversion 2) or a
    mapping by page id (formatversion 1)."""

    def __init__(self, files: list[dict[str, Any]], faults: list[Reply] | None = None) -> None:
        super().__init__(faults)
        self.files = files

    def answer(self, req: Seen) -> Reply:
        q = req.query
        if q.get("action") != "query":
            return Reply(200, {"error": {"code": "badvalue", "info": 'Unrecognized value for parameter "action".'}})
        if q.get("list") == "search":
            return Reply(200, {"batchcomplete": True, "query": {"searchinfo": {"totalhits": len(self.files)},
                                                                 "search": []}})  # fmt: skip
        limit, offset = int(q.get("gsrlimit", "10")), int(q.get("gsroffset", "0"))
        batch = self.files[offset : offset + limit]
        if not batch:
            return Reply(200, {"batchcomplete": True})  # no results: no "query" at all
        pages = [{**f, "index": offset + n + 1} for n, f in enumerate(batch)]
        out: dict[str, Any] = {"batchcomplete": True}
        if offset + limit < len(self.files):
            out["continue"] = {"gsroffset": offset + limit, "continue": "gsroffset||"}
        v2 = q.get("formatversion") == "2"
        out["query"] = {"pages": pages if v2 else {str(p["pageid"]): p for p in pages}}
        return Reply(200, out)


def self_signed(name: str, folder: Any) -> tuple[str, str]:
    """A self-signed certificate for the DNS name ``name``: (cert PEM path, key PEM path) in ``folder``."""
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName([x509.DNSName(name)]), critical=False)
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    cert_path, key_path = f"{folder}/{name}.crt", f"{folder}/{name}.key"
    with open(cert_path, "wb") as f:
        f.write(cert.public_bytes(serialization.Encoding.PEM))
    with open(key_path, "wb") as f:
        f.write(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                  serialization.NoEncryption()))  # fmt: skip
    return cert_path, key_path
