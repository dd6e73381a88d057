"""The lab store: every bench's runs in one PostgreSQL database (issue 24).

The bench's SQLite file stays its journal; ``magbench sync`` (a separate process) pushes
each ended run into the lab store exactly once, and ``runs --station`` / ``show --station``
read it back.  Only the app layer imports this package, and only this package imports
psycopg, lazily (``connection.connect``): a run never waits on the network.

- ``connection``: the lab URL (``[lab] url`` or ``MAGBENCH_LAB_URL``), connecting with a
  timeout, and the one error an unreachable lab gives (exit 4).
- ``schema``: the lab schema, its migrations and the version check every client makes.
- ``register``: a bench's station code and store uid, once.
- ``sync``: the push of a run, chunk by chunk, and its verification on the lab copy.
- ``reader``: the lab store read through the same protocol as the bench's store.
"""
