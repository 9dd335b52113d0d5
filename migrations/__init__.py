"""Alembic environment and versions of the LAMP service database (see ``app.db``)."""
