"""Acquisition against loopback servers with every fault: statuses, reasons, SSRF guard, resume."""

from __future__ import annotations

import io
import json
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from miner_core.acquire.decode import Refused, decode, sniff
from miner_core.acquire.download import DownloadConfig, Item, acquire
from miner_core.acquire.fetch import FetchConfig
from miner_core.acquire.guard import Blocked, HostGuard
from miner_core.acquire.sources import KnnQuery, SourceError, knn_items, url_list_items
from miner_core.errors import InputError
from miner_core.store.file import FileStore
from tests.acquire.hosts import Host, Knn, make_handler, serve
from tests.cli.runner import run

FAST = FetchConfig(
    connect_timeout=1.0, read_timeout=1.5, total_timeout=4.0, max_bytes=2_000_000, retries=3, backoff=0.1
)
GOOD = ["/b.png", "/c.webp", "/d.gif", "/cmyk.jpg", "/gray.png", "/rgba.png", "/palette.png", "/exif.jpg",
        "/flaky.png", "/limited.jpg"]  # fmt: skip
SAME = ["/a.jpg", "/copy-of-a.jpg", "/hop"]  # one image under three URLs (the last by a redirect)
EXPECT = {
    "/noai.jpg": ("skipped", "opted out"),
    "/small.jpg": ("failed", "too small"),
    "/bomb.png": ("failed", "decompression bomb"),
    "/truncated.jpg": ("failed", "cannot decode"),
    "/page.html": ("failed", "content type 'text/html'"),
    "/fake.jpg": ("failed", "magic bytes"),
    "/always500.jpg": ("failed", "HTTP 500 after 4 attempts"),
    "/stall.jpg": ("failed", "timeout"),
    "/endless.jpg": ("failed", "too large"),
    "/to-private": ("skipped", "blocked: host resolves to a non-public address"),
    "/to-metadata": ("skipped", "blocked: host resolves to a non-public address"),
    "/loop1": ("failed", "redirect loop"),
    "/missing.jpg": ("failed", "HTTP 404"),
}


class TestGuard:
    def test_public_and_private_addresses(self) -> None:
        table = {
            "public.example": ["93.184.216.34"],
            "inside.example": ["10.1.2.3"],
            "mixed.example": ["93.184.216.34", "::1"],
        }
        g = HostGuard(resolver=lambda h, p: table[h])
        g.check("https://public.example/x.jpg")
        for url, why in [
            ("http://inside.example/", "10.1.2.3"),
            ("http://mixed.example/", "::1"),  # every address must be public
            ("http://127.0.0.1:8080/", "127.0.0.1"),
            ("http://[::ffff:169.254.169.254]/", "::ffff:a9fe:a9fe"),
        ]:
            with pytest.raises(Blocked) as e:
                g.check(url)
            assert str(e.value) == "host resolves to a non-public address"  # the recorded reason: no address
            assert why in e.value.detail  # the log's detail names it
        for url, why in [
            ("ftp://public.example/x", "scheme 'ftp'"),
            ("file:///etc/passwd", "scheme 'file'"),
            ("javascript:alert(1)", "scheme"),
        ]:
            with pytest.raises(Blocked, match=why):
                g.check(url)

    def test_allow_list_is_by_host_and_port(self) -> None:
        g = HostGuard(["127.0.0.1:9000"])
        g.check("http://127.0.0.1:9000/a")
        with pytest.raises(Blocked):
            g.check("http://127.0.0.1:9001/a")


class TestDecode:
    def test_sniff(self) -> None:
        assert sniff(b"\x89PNG\r\n\x1a\n....") == "png"
        with pytest.raises(Refused, match="magic"):
            sniff(b"<html>")

    def test_exif_orientation_is_applied(self) -> None:
        from tests.acquire.hosts import exif_rotated_jpeg

        d = decode(exif_rotated_jpeg(), min_side=16)
        assert d.rgb.shape == (120, 80, 3) and d.original_size == (120, 80)

    def test_resize_policy(self) -> None:
        from tests.acquire.hosts import image_bytes

        d = decode(image_bytes("PNG", size=(3000, 1500)), max_side=1024)
        assert d.rgb.shape == (512, 1024, 3) and d.original_size == (3000, 1500)


@pytest.fixture(scope="module")
def hosts() -> tuple[str, str, Host, Host]:
    private = Host()
    with serve(make_handler(private)) as private_url:
        public = Host()
        with serve(make_handler(public, redirect_target=private_url)) as public_url:
            yield public_url, private_url, public, private


def test_fault_matrix_and_resume(hosts: tuple[str, str, Host, Host], tmp_path: Path) -> None:
    public_url, _, public, private = hosts
    port = public_url.rsplit(":", 1)[1]
    guard = HostGuard([f"127.0.0.1:{port}"])  # the test host only: the 'private' one stays blocked
    items = [Item(public_url + p) for p in [*GOOD, *SAME, *EXPECT]] + [Item("ftp://127.0.0.1/x.jpg")]
    store = FileStore(f"file://{tmp_path}/store")
    cfg = DownloadConfig(concurrency=8, per_host=8, fetch=FAST)
    t0 = time.monotonic()
    rep = acquire(items, tmp_path / "out", tmp_path / "report.json", guard, store, cfg)
    elapsed = time.monotonic() - t0
    by = {r.url.replace(public_url, ""): r for r in rep.items.values()}
    for p in GOOD:
        assert by[p].status == "ok", (p, by[p].reason)
        assert Path(by[p].path).is_file() and store.exists(by[p].store_key)
        assert np.asarray(Image.open(by[p].path)).shape[2] == 3  # every colour mode ends RGB
    same = sorted(by[p].status for p in SAME)
    assert same == ["duplicate", "duplicate", "ok"]  # whichever finished first is kept; the others point at it
    assert all("same bytes as" in (by[p].reason or "") for p in SAME if by[p].status == "duplicate")
    for p, (status, why) in EXPECT.items():
        assert by[p].status == status and why in (by[p].reason or ""), (p, by[p])
    assert by["ftp://127.0.0.1/x.jpg"].status == "skipped" and "scheme 'ftp'" in by["ftp://127.0.0.1/x.jpg"].reason
    assert sum(private.hits.values()) == 0  # the private host was never contacted
    ok_shas = [r.sha256 for r in rep.items.values() if r.status == "ok"]
    assert len(ok_shas) == len(set(ok_shas)) == len(GOOD) + 1  # every good image stored exactly once
    assert len(list(store.keys())) == len(GOOD) + 1
    assert elapsed < 30, elapsed  # stalled and endless hosts are cut by their limits
    saved = json.loads((tmp_path / "report.json").read_text())
    assert saved["counts"] == rep.counts() and {"url", "status", "reason", "sha256", "path"} <= set(saved["items"][0])

    # resume: nothing final is fetched again; failed URLs are retried
    before = dict(public.hits)
    rep2 = acquire(items, tmp_path / "out", tmp_path / "report.json", guard, store, cfg)
    refetched = {p for p in public.hits if public.hits[p] > before.get(p, 0)}
    assert not refetched & {*GOOD, *SAME, "/noai.jpg"}
    assert "/missing.jpg" in refetched
    assert rep2.counts() == rep.counts()


class TestSources:
    def test_url_lists(self, tmp_path: Path) -> None:
        (tmp_path / "a.txt").write_text("# comment\nhttp://x/1.jpg\n\nhttp://x/2.jpg\n")
        (tmp_path / "a.csv").write_text("url,caption\nhttp://x/1.jpg,a chair\nhttp://x/2.jpg,\n")
        (tmp_path / "a.tsv").write_text("url\tcaption\nhttp://x/1.jpg\ta chair\n")
        (tmp_path / "a.jsonl").write_text('{"url": "http://x/1.jpg", "caption": "a chair"}\n')
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(pa.table({"url": ["http://x/1.jpg"], "caption": ["a chair"]}), tmp_path / "a.parquet")
        assert [i.url for i in url_list_items(tmp_path / "a.txt")] == ["http://x/1.jpg", "http://x/2.jpg"]
        for ext in ("csv", "tsv", "jsonl", "parquet"):
            first = next(url_list_items(tmp_path / f"a.{ext}"))
            assert first.url == "http://x/1.jpg" and first.caption == "a chair", ext
        (tmp_path / "b.csv").write_text("link\nhttp://x\n")
        with pytest.raises(InputError, match="no 'url' column"):
            list(url_list_items(tmp_path / "b.csv"))

    def test_knn_request_and_retries(self) -> None:
        knn = Knn(["http://h/1.jpg", "http://h/2.jpg", "http://h/1.jpg"], fail=2)
        with serve(knn.handler()) as url:
            items = list(knn_items(KnnQuery("chair", num_images=10), url, retries=3, backoff=0.05))
        assert [i.url for i in items] == ["http://h/1.jpg", "http://h/2.jpg"]  # deduplicated
        body = knn.requests[-1]
        assert len(knn.requests) == 3 and body["text"] == "chair" and body["modality"] == "image"
        assert body["use_safety_model"] and body["use_violence_detector"] and body["deduplicate"]
        assert body["indice_name"] == "laion5B-L-14" and body["num_images"] == 10

    def test_knn_down_is_a_clear_error(self) -> None:
        knn = Knn([], garbage=True)
        with serve(knn.handler()) as url, pytest.raises(SourceError, match="not JSON"):
            list(knn_items(KnnQuery("chair"), url, retries=1, backoff=0.01))


def test_cli_acquire_by_prompt(hosts: tuple[str, str, Host, Host], tmp_path: Path) -> None:
    public_url, _, _, _ = hosts
    knn = Knn([public_url + "/a.jpg", public_url + "/b.png", public_url + "/to-private"])
    with serve(knn.handler()) as knn_url:
        port = public_url.rsplit(":", 1)[1]
        env = {"SHAPEMINER_DOWNLOAD_ALLOW_HOSTS": f"127.0.0.1:{port}", "SHAPEMINER_STORE_URL": f"file://{tmp_path}/s",
               "SHAPEMINER_KNN_ENDPOINT": knn_url}  # fmt: skip
        out, rep = str(tmp_path / "o"), str(tmp_path / "r.json")
        args = ["--prompt", "chair", "--source", "clip-retrieval", "--num-images", "3", "--out", out, "--report", rep]
        r = run("acquire", *args, env=env)
    assert r.returncode == 0, r.stderr
    counts = json.loads((tmp_path / "r.json").read_text())["counts"]
    assert counts == {"ok": 2, "skipped": 1}
    assert "ok 2, duplicate 0, skipped 1, failed 0" in r.stdout
    assert "clip-retrieval: asked 3, named 3, ok 2, skipped 1" in r.stderr  # the source's yield


def test_wikimedia_source_records_licence_and_artist() -> None:
    from http.server import BaseHTTPRequestHandler

    from miner_core.acquire.sources import wikimedia_items

    seen: list[str] = []

    class Commons(BaseHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

        def do_GET(self) -> None:
            seen.append(self.path)
            pages = {
                "2": {"index": 2, "title": "File:Chair b.png", "imageinfo": [{"url": "https://upload.example/b.png",
                      "extmetadata": {"LicenseShortName": {"value": "CC0"}}}]},
                "1": {"index": 1, "title": "File:Chair a.jpg", "imageinfo": [{"url": "https://upload.example/a.jpg",
                      "extmetadata": {"LicenseShortName": {"value": "CC BY-SA 4.0"}, "Artist": {"value": "Ada"}}}]},
            }  # fmt: skip
            body = json.dumps({"query": {"pages": pages}}).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

    with serve(Commons) as url:
        items = list(wikimedia_items("chair", 5, endpoint=url))
    assert [i.url for i in items] == ["https://upload.example/a.jpg", "https://upload.example/b.png"]
    assert items[0].licence == "CC BY-SA 4.0" and items[0].attribution == "Ada" and items[1].licence == "CC0"
    assert "gsrsearch=filetype%3Abitmap+chair" in seen[0] and "iiprop=url%7Cextmetadata" in seen[0]


def test_near_duplicates_user_agent_and_originals(tmp_path: Path) -> None:
    from tests.acquire.hosts import Files, image_bytes

    png = image_bytes("PNG", size=(160, 120), seed=21)
    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=70)  # the same picture, other bytes
    files = Files({"/orig.png": ("image/png", png), "/recompressed.jpg": ("image/jpeg", buf.getvalue())})
    with serve(files.handler()) as url:
        guard = HostGuard([url.replace("http://", "")])
        store = FileStore(f"file://{tmp_path}/s")
        cfg = DownloadConfig(concurrency=1, per_host=1, keep_originals=True, contact="ops@shapes.example", fetch=FAST)
        rep = acquire([Item(url + p) for p in files.files], tmp_path / "o", tmp_path / "r.json", guard, store, cfg)
    agents = [r.headers.get("user-agent", "") for r in files.requests]
    statuses = {r.url.replace(url, ""): r for r in rep.items.values()}
    assert statuses["/orig.png"].status == "ok"
    assert (
        statuses["/recompressed.jpg"].status == "duplicate"
        and "perceptual hash" in statuses["/recompressed.jpg"].reason
    )
    assert agents and all(a.startswith("ShapeMiner/") and "ops@shapes.example" in a for a in agents)
    kinds = sorted(k.split("/")[0] for k in store.keys())
    assert kinds == ["images", "originals"]  # the PNG kept as it came, beside the stored JPEG


def test_a_downloaded_cutout_keeps_its_alpha_as_the_mask(tmp_path: Path) -> None:
    """A PNG with transparency is stored as ``<sha256>.png`` with its alpha (resized with the pixels by the
    resize policy), and the masks stage takes that alpha as its mask; an opaque RGBA stays a JPEG."""
    from miner_core.io.images import read_image
    from miner_core.pipeline.mining import prepare_masks
    from tests.acquire.hosts import Files, image_bytes

    rgb = np.asarray(Image.open(io.BytesIO(image_bytes("PNG", size=(400, 200), seed=31))).convert("RGB"))
    alpha = np.zeros((200, 400), np.uint8)
    alpha[40:160, 100:300] = 255  # the object: a box, half the width, three fifths of the height
    buf = io.BytesIO()
    Image.fromarray(np.dstack([rgb, alpha]), "RGBA").save(buf, format="PNG")
    files = Files({"/cut.png": ("image/png", buf.getvalue()),
                   "/opaque.png": ("image/png", image_bytes("PNG", "RGBA", size=(160, 120), seed=32))})  # fmt: skip
    with serve(files.handler()) as url:
        guard = HostGuard([url.replace("http://", "")])
        store = FileStore(f"file://{tmp_path}/s")
        cfg = DownloadConfig(concurrency=1, per_host=1, max_side=200, fetch=FAST)
        rep = acquire([Item(url + p) for p in files.files], tmp_path / "o", tmp_path / "r.json", guard, store, cfg)
    by = {r.url.replace(url, ""): r for r in rep.items.values()}
    cut, opaque = by["/cut.png"], by["/opaque.png"]
    assert cut.status == opaque.status == "ok"
    assert Path(cut.path).suffix == ".png" and cut.store_key.endswith(".png")
    assert Path(opaque.path).suffix == ".jpg" and opaque.store_key.endswith(".jpg")
    pixels, mask = read_image(Path(cut.path))
    assert pixels.shape == (100, 200, 3) and mask is not None  # resized to 200 on the longer side
    expected = np.zeros((100, 200), bool)
    expected[20:80, 50:150] = True
    assert np.mean(mask != expected) < 0.01  # only the resampled edge may differ
    small = np.asarray(Image.fromarray(rgb).resize((200, 100), Image.Resampling.LANCZOS)).astype(int)
    assert np.abs(pixels[25:75, 55:145].astype(int) - small[25:75, 55:145]).mean() < 2  # the object's own pixels
    assert (pixels[:15] == 255).all()  # the transparent rest composited on white
    pm = prepare_masks(tmp_path / "o" / "images", tmp_path / "run", "grabcut", {}, strict=True)
    assert pm.sources.get("alpha") == 1  # the opaque noise goes to grabcut (which may refuse it)
    assert np.array_equal(np.asarray(Image.open(pm.folder / f"{cut.sha256}.png")) > 127, mask)
