"""harvest_store: the database the service and the workers share, and nothing of what they keep
in it beyond the rows' shape: the engine and its clock (`db`), the tables (`tables`, one
MetaData for one Alembic history), time-sortable ids (`ids`), the policy files (`blobs`) and the
settings naming where they are (`config`). It imports no other harvest package."""
