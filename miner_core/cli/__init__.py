"""The ``shapeminer`` command line: :mod:`miner_core.cli.app` holds the typer app and what its commands
share; each command group is a module of its own (``world``, ``stages``, ``catalogue``, ``models``,
``service``), imported here so that its commands register on the app."""

# the order of these imports is the order of the commands in --help
# isort: off
from miner_core.cli import world  # noqa: F401  (registers its commands)
from miner_core.cli import models  # noqa: F401  (registers its commands)
from miner_core.cli import stages  # noqa: F401  (registers its commands)
from miner_core.cli import catalogue  # noqa: F401  (registers its commands)
from miner_core.cli import service  # noqa: F401  (registers its commands)
# isort: on
from miner_core.cli.app import app, console, err_console, load_settings, main, progress

__all__ = ["app", "console", "err_console", "load_settings", "main", "progress"]

if __name__ == "__main__":
    main()
