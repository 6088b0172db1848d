"""``shapeminer bench``: benchmark suites that write their figures to ``benchmarks/``.

One module a suite, named after it (``synth``, ``metrics``, ``geometry``, ``perturbed``, ``speed``,
``features``, ``real``, ``threshold``, ``acquire``, ``captions``, ``service``, ``lifecycle``,
``concurrency``); ``common`` holds what they share and ``runner`` lists them
(:data:`miner_core.bench.runner.SUITES`) and writes ``benchmarks/<suite>.json`` and ``<suite>.md``.
"""
