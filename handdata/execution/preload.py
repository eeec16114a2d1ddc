"""Imported once by the worker pool's fork server, so that every worker starts with handdata loaded.

pyarrow imports pandas on its first array conversion (0.3 s); doing that here, before the fork, keeps it out of
every worker's first unit. A run adds its own modules (a conversion: its converter; jobs.start_workers). The fork
server also dies with the process that started it (a `kill -9` of a run leaves nothing behind); each worker does
the same with the fork server (jobs._init_worker).
"""

import pyarrow as pa

import handdata.execution.convert  # noqa: F401
from handdata.execution.procs import die_with_parent

die_with_parent()
pa.array([0])
