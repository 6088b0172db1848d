"""Object stores: content-addressed keys, path-traversal refusal, atomic file writes, S3 over HTTP."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from miner_core.errors import InputError, UnknownNameError
from miner_core.store.base import check_key, content_key
from miner_core.store.file import FileStore
from miner_core.store.s3 import S3Store, StoreError
from miner_core.store.schemes import open_store
from tests.conftest import S3Endpoint


class TestKeys:
    def test_content_key(self) -> None:
        h = hashlib.sha256(b"abc").hexdigest()
        assert content_key(b"abc", "meshes", ".glb") == f"meshes/{h[:2]}/{h}.glb"

    @pytest.mark.parametrize("key", ["../etc/passwd", "/abs/x", "meshes/00/../../x", "meshes\\00\\x", "x"])
    def test_untrusted_keys_are_refused(self, key: str) -> None:
        with pytest.raises(InputError, match="content-addressed"):
            check_key(key)

    def test_a_key_is_matched_whole(self) -> None:
        key = content_key(b"abc", "meshes", ".glb")
        assert check_key(key) == key
        for bad in (key + "\n", key + "\r\n", "\n" + key, key + " ", key + "\x00"):
            with pytest.raises(InputError, match="content-addressed"):
                check_key(bad)

    def test_untrusted_kind_or_suffix(self) -> None:
        with pytest.raises(InputError, match="kind"):
            content_key(b"x", "../up")
        with pytest.raises(InputError, match="suffix"):
            content_key(b"x", "meshes", "/../x")
        for kind, suffix in (("meshes\n", ".glb"), ("meshes", ".glb\n")):  # a trailing newline passed `$`
            with pytest.raises(InputError, match=r"kind|suffix"):
                content_key(b"x", kind, suffix)

    def test_unknown_scheme(self) -> None:
        with pytest.raises(UnknownNameError, match="file, s3"):
            open_store("ftp://host/x")


class TestFileStore:
    def test_roundtrip_dedupe_and_listing(self, tmp_path: Path) -> None:
        st = FileStore(f"file://{tmp_path}/s")
        k1 = st.put(b"mesh bytes", "meshes", ".ply")
        assert st.put(b"mesh bytes", "meshes", ".ply") == k1  # written once
        k2 = st.put(b"png", "thumbnails", ".png")
        assert st.get(k1) == b"mesh bytes" and st.exists(k2)
        assert sorted(st.keys()) == sorted([k1, k2])
        st.delete(k2)
        assert not st.exists(k2) and list(st.keys()) == [k1]
        with pytest.raises(InputError, match="no such object"):
            st.get(k2)

    def test_failed_write_leaves_nothing(self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        import os

        st = FileStore(f"file://{tmp_path}/s")

        def boom(src: str, dst: str) -> None:
            raise OSError("disk full")

        monkeypatch.setattr(os, "replace", boom)
        with pytest.raises(OSError, match="disk full"):
            st.put(b"data", "meshes", ".ply")
        assert list((tmp_path / "s").rglob("*.*")) == [] and list(st.keys()) == []


@pytest.mark.s3
class TestS3Store:
    def test_roundtrip_multipart_and_listing(self, s3_endpoint: S3Endpoint) -> None:
        s3_endpoint.client().create_bucket(Bucket="roundtrip")
        st = S3Store("s3://roundtrip/mined", s3_endpoint.url, "us-east-1", "test", "test")
        small = st.put(b"abc", "meshes", ".glb")
        big_data = bytes(range(256)) * (40 * 1024 + 3)  # ~10 MiB: above the multipart threshold
        big = st.put(big_data, "meshes", ".ply")
        assert st.get(small) == b"abc" and st.get(big) == big_data
        assert sorted(st.keys()) == sorted([small, big])
        names = [o["Key"] for o in s3_endpoint.client().list_objects_v2(Bucket="roundtrip")["Contents"]]
        assert all(n.startswith("mined/meshes/") for n in names)
        st.delete(small)
        assert not st.exists(small)
        with pytest.raises(InputError, match="no such object"):
            st.get(small)

    def test_unreachable_endpoint_is_a_clear_error(self) -> None:
        st = S3Store("s3://b", "http://127.0.0.1:9", "us-east-1", "test", "test", max_attempts=1, connect_timeout=0.5)
        with pytest.raises(StoreError, match=r"s3://b \(endpoint http://127\.0\.0\.1:9\)"):
            st.put(b"x", "meshes")

    def test_from_settings(self, s3_endpoint: S3Endpoint, monkeypatch: pytest.MonkeyPatch) -> None:
        from miner_core.settings import get_settings

        s3_endpoint.client().create_bucket(Bucket="configured")
        for k, v in {"ENDPOINT_URL": s3_endpoint.url, "REGION": "us-east-1", "ACCESS_KEY_ID": "test",
                     "SECRET_ACCESS_KEY": "test"}.items():  # fmt: skip
            monkeypatch.setenv(f"SHAPEMINER_S3_{k}", v)
        get_settings.cache_clear()
        try:
            st = open_store("s3://configured")
            assert st.get(st.put(b"hello", "images", ".jpg")) == b"hello"
        finally:
            get_settings.cache_clear()
