"""Alembic's migrations of the sessions store (``env.py`` and ``versions/``); run by
:func:`lapsight.assessment.sessions.open_db` and ``lapsight db migrate``, never by hand."""
