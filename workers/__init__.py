"""The job layer: a durable queue on SQLite or PostgreSQL and the worker processes that drain it.

Depends on harvest_core only, never on the service: the service imports from here (the tables,
the engine helper, the store) so that both agree on one schema and one set of queue SQL.
"""
