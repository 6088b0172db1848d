"""Shape Miner core library: the 3DMiner method as plain, typed functions.

This package never imports Prefect; orchestration lives in ``flows/``.
"""

__version__ = "0.1.0"
