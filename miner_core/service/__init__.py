"""The catalogue service: a JSON API, a shape gallery and an ops page over the catalogue and the store.

Modules: :mod:`.app` (the FastAPI app factory and error handling), :mod:`.schemas` (request and response
models), :mod:`.api` (the JSON endpoints), :mod:`.gallery` (server-rendered pages), :mod:`.auth` (the
bearer token of the writes), :mod:`.metrics` (Prometheus), :mod:`.launcher` (how ``POST /api/runs`` starts
a run), :mod:`.overlay` (reprojected silhouettes), :mod:`.redact` (no internal paths in responses).
"""
