"""Imported once by the worker pool's fork server, so that every worker starts with handdata loaded.

pyarrow imports pandas on its first array conversion (0.3 s); doing that here, before the fork, keeps it out of
every worker's first unit.
"""

import pyarrow as pa

import handdata.converters  # noqa: F401  (the registry and every converter)
import handdata.run  # noqa: F401

pa.array([0])
