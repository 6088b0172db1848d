"""The shape catalogue: SQL tables of runs, images, clusters, shapes and poses, with Alembic migrations."""
