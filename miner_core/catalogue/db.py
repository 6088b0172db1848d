"""Catalogue connections and migrations.

:func:`open_catalogue` connects to a database URL (SQLite file by default, PostgreSQL in production),
checks that it is reachable -- an unreachable server is a :class:`CatalogueError` naming the URL with its
password masked -- and, for a new SQLite file, applies the migrations. :func:`upgrade` runs Alembic to
``head`` (``shapeminer db upgrade``); the migration scripts live in ``miner_core/catalogue/migrations``.
SQLite connections enforce foreign keys and wait up to 30 s for a writer's lock.
"""

from __future__ import annotations

import re
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import Engine, create_engine, event, inspect, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from miner_core.errors import ShapeMinerError
from miner_core.settings import mask_url_credentials

MIGRATIONS = Path(__file__).parent / "migrations"


class CatalogueError(ShapeMinerError):
    """The catalogue database cannot be used (unreachable, not migrated, bad URL)."""


def make_engine(url: str, pool_size: int | None = None, pre_ping: bool = True) -> Engine:
    """An engine for ``url``; SQLite gets foreign keys on, a 30 s busy timeout and its folder created.
    ``pool_size`` (server databases): connections kept open, as many again allowed on top (default 5 + 10);
    a server with many request threads sets it so that no request opens a connection of its own.
    ``pre_ping``: test each pooled connection with a round trip when it is checked out (pessimistic
    disconnect handling, the default). A latency-bound reader (the web service) turns it off and relies on
    SQLAlchemy's optimistic handling instead: a request that meets a dead connection fails once (a 503) and
    the whole pool is invalidated, so the next requests reconnect; connections are also recycled hourly."""
    try:
        u = make_url(url)
    except ArgumentError:
        raise CatalogueError(f"{mask_url_credentials(url)}: not a database URL") from None
    if u.get_backend_name() == "sqlite":
        if u.database and u.database != ":memory:":
            Path(u.database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(u, connect_args={"timeout": 30})

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn, _record) -> None:  # type: ignore[no-untyped-def]
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

        return engine
    connect_args = {"connect_timeout": 10} if u.get_backend_name() == "postgresql" else {}
    pool = {"pool_size": pool_size, "max_overflow": pool_size} if pool_size else {}
    return create_engine(u, pool_pre_ping=pre_ping, pool_recycle=3600, connect_args=connect_args, **pool)


def _config(engine: Engine):  # type: ignore[no-untyped-def]
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.set_main_option("sqlalchemy.url", engine.url.render_as_string(hide_password=False).replace("%", "%%"))
    return cfg


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Apply the migrations up to ``revision`` in one transaction."""
    from alembic import command

    cfg = _config(engine)
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, revision)


def current_revision(engine: Engine) -> str | None:
    """The revision the database is at (None when it was never migrated)."""
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def head_revision() -> str:
    """The newest migration's revision."""
    from alembic.script import ScriptDirectory

    head = ScriptDirectory(str(MIGRATIONS)).get_current_head()
    assert head is not None
    return head


def check_reachable(engine: Engine) -> None:
    """Raise :class:`CatalogueError` (URL with the password masked) when the database does not answer."""
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
    except OperationalError as e:
        reason = str(e.orig).strip().splitlines()[0] if e.orig is not None else str(e)
        raise CatalogueError(
            f"{mask_url_credentials(str(engine.url.render_as_string(hide_password=False)))}: "
            f"database unreachable ({reason})"
        ) from None


def _upgrade_sqlite(engine: Engine) -> None:
    """Upgrade a SQLite catalogue under a lock file beside it (``<file>.migrate.lock``), checking the revision
    again once the lock is held: several processes that open a new catalogue at once (a run's command and the
    service watching it) must not each create the tables (Python's sqlite3 commits before DDL, so the
    migration's transaction does not serialise them). An in-memory database needs no lock."""
    from filelock import FileLock

    db = engine.url.database
    if not db or db == ":memory:":
        upgrade(engine)
        return
    with FileLock(f"{db}.migrate.lock", timeout=120):
        if current_revision(engine) != head_revision():
            upgrade(engine)


def open_catalogue(
    url: str, auto_upgrade_sqlite: bool = True, pool_size: int | None = None, pre_ping: bool = True
) -> sessionmaker[Session]:
    """A session factory on ``url`` (see the module docstring). A database behind the migrations raises
    :class:`CatalogueError` telling to run ``shapeminer db upgrade`` -- except a SQLite file, which is
    upgraded in place when ``auto_upgrade_sqlite``. ``pool_size``, ``pre_ping``: see :func:`make_engine`."""
    engine = make_engine(url, pool_size, pre_ping)
    check_reachable(engine)
    rev = current_revision(engine)
    if rev != head_revision():
        if engine.url.get_backend_name() == "sqlite" and auto_upgrade_sqlite:
            _upgrade_sqlite(engine)
        else:
            raise CatalogueError(
                f"{mask_url_credentials(url)}: catalogue at revision {rev or 'none'}, code needs {head_revision()}; "
                "run `shapeminer db upgrade`"
            )
    return sessionmaker(engine, expire_on_commit=False)


def table_names(engine: Engine) -> list[str]:
    """The catalogue's tables present in the database (sorted, without Alembic's own)."""
    return sorted(t for t in inspect(engine).get_table_names() if t != "alembic_version")


@contextmanager
def scratch_database(admin_url: str, prefix: str, migrate: bool = False) -> Iterator[str]:
    """A new, empty PostgreSQL database on the server of ``admin_url`` (a role that may create databases),
    named ``<prefix>_<random>``, migrated to head when ``migrate``; its URL is yielded and the database is
    dropped afterwards, connections and all. For tests and benchmarks, never for a catalogue."""
    if not re.fullmatch(r"[a-z_][a-z0-9_]{0,40}", prefix):
        raise CatalogueError(f"{prefix!r}: not a database name prefix (lower-case letters, digits, _)")
    name = f"{prefix}_{uuid.uuid4().hex[:10]}"
    admin = create_engine(make_url(admin_url), isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    url = make_url(admin_url).set(database=name).render_as_string(hide_password=False)
    try:
        if migrate:
            engine = make_engine(url)
            upgrade(engine)
            engine.dispose()
        yield url
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()
