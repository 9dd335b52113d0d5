"""The LAMP HTTP service (FastAPI): settings, database, map registry, routes, errors.

Public entry points: :func:`app.main.create_app`, :class:`app.settings.Settings`,
:func:`app.cli.add_serve_subparser` / :func:`app.cli.run_serve`.
"""
