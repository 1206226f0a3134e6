"""The HTTP API: FastAPI app, auth, schemas, the service's tables and their migrations.

Built by `service.main.create_app(settings)`; nothing is created at import time."""
