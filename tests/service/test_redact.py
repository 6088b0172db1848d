"""What a client sees of an image's source (:func:`miner_core.service.redact.public_source`)."""

from __future__ import annotations

import pytest

from miner_core.service.redact import public_source


@pytest.mark.parametrize(
    ("source", "shown"),
    [
        # a URL keeps where it points (host and port) and loses credentials, a signed URL's token and the fragment
        ("http://127.0.0.1:8731/img_0000.jpg", "http://127.0.0.1:8731/img_0000.jpg"),
        ("https://user:secret@images.example.org:8443/a/b.jpg?sig=abc#top", "https://images.example.org:8443/a/b.jpg"),
        (
            "https://upload.wikimedia.org/wikipedia/commons/a/ab/Chair.jpg",
            "https://upload.wikimedia.org/wikipedia/commons/a/ab/Chair.jpg",
        ),
        ("http://[2001:db8::1]:8080/x.png?token=1", "http://[2001:db8::1]:8080/x.png"),
        ("http://[::1]/x.png", "http://[::1]/x.png"),
        ("http://host.example:99999/x.png", "http://host.example/x.png"),  # a port out of range: the host alone
        # a local file: its name only, never the server's path
        ("/srv/shapeminer/photos/chair 1.jpg", "chair 1.jpg"),
        ("C:\\Users\\ann\\Pictures\\mug.png", "mug.png"),
        ("photos/dino/", "dino"),
        (None, None),
    ],
)
def test_public_source(source: str | None, shown: str | None) -> None:
    assert public_source(source) == shown
