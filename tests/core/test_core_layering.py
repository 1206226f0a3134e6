"""The layering (service -> workers -> harvest_core): the core imports no web, SQL or queue
code, so it runs as a library, in the CLI and in a worker alike."""

from __future__ import annotations

import subprocess
import sys


def test_harvest_core_imports_no_web_sql_or_queue_code():
    code = (
        "import sys, harvest_core.evaluation.evaluate, harvest_core.attacks, harvest_core.sim.simulate, "
        "harvest_core.evaluation.reference, harvest_core.evaluation.gate\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in {'fastapi', 'sqlalchemy', 'starlette', "
        "'uvicorn', 'workers', 'service', 'alembic', 'psycopg'}]\n"
        "print(','.join(bad)); sys.exit(1 if bad else 0)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, f"harvest_core pulled in: {done.stdout.strip()} {done.stderr[-300:]}"
