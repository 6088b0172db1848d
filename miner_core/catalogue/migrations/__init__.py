"""Alembic migrations of the catalogue (run by :func:`miner_core.catalogue.db.upgrade`)."""
