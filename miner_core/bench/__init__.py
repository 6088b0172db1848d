"""``shapeminer bench``: benchmark suites that write their figures to ``benchmarks/``.

One module a suite (or two close ones): ``world`` (synth, metrics), ``geometry`` (geometry, perturbed),
``speed``, ``features``, ``real``, ``threshold``, ``acquire``, ``captions``, ``service``, ``ops``
(lifecycle, concurrency); ``common`` holds what they share and ``runner`` lists them
(:data:`miner_core.bench.runner.SUITES`) and writes ``benchmarks/<suite>.json`` and ``<suite>.md``.
"""
