"""`--executor ray`: the runner's units (or a label stage's shards) as Ray tasks on a cluster.

A task gets everything it needs in its arguments: the unit's payload, with the per-unit extracts discovery wrote
(files under the scratch folder, e.g. an AssemblyHands camera's annotations) shipped as bytes and landed in the
task's own temporary folder, so no worker reads a path only the head has. ROOT must be readable at the same path
on every node (a shared file system). On another node the task writes its shard files locally and returns their
bytes; on the head's node it writes them into the head's temporary folder directly. Either way the head alone
puts files in OUT and records them (placing, unit records, the manifest), exactly as in a local run, so the
output is the same bytes.
At most `2 x the cluster's CPUs` tasks are in flight (the results' bytes are bounded by that). Ray is imported
only here, only when asked for.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from handdata.io.errors import EnvironmentFailure, HanddataError
from handdata.execution.procs import WORKER_DIED

log = logging.getLogger(__name__)
IN_FLIGHT_PER_CPU = 2
WRITE_IN_PLACE_ON_HEAD_NODE = True  # False: every task returns its files' bytes, as on a node without the head's disk


def require_ray():
    from handdata.core.extras import require

    return require("ray", "--executor ray")


def connect(address: str | None):
    """The Ray module, connected: to `address`, to the Ray this process already runs, or else to a local head
    started for this run (see _LocalHead). Returns (ray, what to close after: None or the head)."""
    ray = require_ray()
    if ray.is_initialized():
        return ray, None
    head = None
    if address is None and sys.platform.startswith("linux"):
        head = _LocalHead()
        address = head.address
    try:
        _init(ray, address, wait=head is not None)
    except BaseException:
        if head is not None:
            head.close()
        raise
    return ray, head


def _reachable(address: str, seconds: float = 5.0) -> None:
    """HanddataError unless something accepts a TCP connection at the address (host:port, or ray://host:port):
    ray.init would otherwise retry a dead address for minutes."""
    host, _, port = address.split("://", 1)[-1].rpartition(":")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=seconds):
            return
    except ValueError:
        raise HanddataError(None, None, f"--ray-address {address!r}: expected host:port or ray://host:port") from None
    except OSError as exc:
        raise HanddataError(None, None, f"--ray-address {address}: no Ray there ({exc.strerror or exc}); start it "
                            "with `ray start --head`, or leave the address out for a Ray of this run") from None


def _auth_hint() -> str:
    """Ray 2.60 (the last for Python 3.10): `ray start` turns token authentication on where a token file exists
    (~/.ray/auth_token) and RAY_AUTH_MODE is unset, but a driver connecting to it does not: it is refused."""
    if "RAY_AUTH_MODE" in os.environ or not (Path.home() / ".ray" / "auth_token").is_file():
        return ""
    return ("; ~/.ray/auth_token exists, so `ray start` may have turned token authentication on: set "
            "RAY_AUTH_MODE=token here too")


def _init(ray, address: str | None, wait: bool) -> None:
    if address is not None and not wait:
        _reachable(address)
    deadline = time.monotonic() + (60 if wait else 0)
    while True:
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
            return
        except ConnectionError as exc:
            if time.monotonic() > deadline:
                raise HanddataError(None, None,
                                    f"--ray-address {address}: cannot connect ({exc}){_auth_hint()}") from None
            time.sleep(0.5)


class _LocalHead:
    """A Ray head on this machine for one run, kept by handdata.execution.raykeeper: when this process ends, however it
    ends (a kill -9 included), every process of that Ray goes with it. ray.init() alone leaves its agents running
    for a minute or more after a killed driver."""

    def __init__(self):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.address = f"127.0.0.1:{port}"
        self.temp = tempfile.mkdtemp(prefix="handdata-ray-")  # Ray's sessions and sockets: not the shared /tmp/ray
        self.log = open(os.path.join(self.temp, "head.log"), "wb")
        start = [sys.executable, "-c", "from ray.scripts.scripts import main; main()", "start", "--head", "--block",
                 f"--port={port}", f"--num-cpus={os.cpu_count() or 1}", "--include-dashboard=false",
                 "--disable-usage-stats", f"--temp-dir={self.temp}"]
        self.keeper = subprocess.Popen([sys.executable, "-m", "handdata.execution.raykeeper", str(os.getpid()), self.temp,
                                        "--", *start], stdout=self.log, stderr=subprocess.STDOUT,
                                       stdin=subprocess.DEVNULL)
        log.info("started a local Ray head at %s (log %s)", self.address, self.log.name)

    def close(self) -> None:
        self.keeper.terminate()
        try:
            self.keeper.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.keeper.kill()
        self.log.close()
        shutil.rmtree(self.temp, ignore_errors=True)


@dataclasses.dataclass(frozen=True)
class _Shipped:
    name: str  # the file's path relative to the scratch folder


def ship(value: Any, scratch: Path) -> tuple[Any, dict[str, bytes]]:
    """`value` with every Path under `scratch` replaced by a _Shipped marker, and those files' bytes."""
    files: dict[str, bytes] = {}
    scratch = scratch.resolve()

    def visit(v):
        if isinstance(v, Path):
            try:
                rel = v.resolve().relative_to(scratch).as_posix()
            except ValueError:
                return v
            files[rel] = v.read_bytes()
            return _Shipped(rel)
        return _map(v, visit)

    return visit(value), files


def land(value: Any, files: dict[str, bytes], folder: Path) -> Any:
    """The inverse of ship(): the files written under `folder`, the markers replaced by their paths."""
    for rel, data in files.items():
        path = folder / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)

    def visit(v):
        return folder / v.name if isinstance(v, _Shipped) else _map(v, visit)

    return visit(value)


def _map(v: Any, fn: Callable[[Any], Any]) -> Any:
    """`fn` applied to the parts of a dataclass, tuple, list or dict (a copy; frozen dataclasses included)."""
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        out = copy.copy(v)
        for f in dataclasses.fields(v):
            object.__setattr__(out, f.name, fn(getattr(v, f.name)))
        return out
    if isinstance(v, tuple):
        return tuple(fn(x) for x in v)
    if isinstance(v, list):
        return [fn(x) for x in v]
    if isinstance(v, dict):
        return {k: fn(x) for k, x in v.items()}
    return v


def _run_shipped(task: Callable, job: Any, files: dict[str, bytes], home: tuple[str, str]):
    """In a Ray worker: land the job's files, run `task(job, folder)`, return (its result, its output files' bytes).
    On the head's own node (`home`: its node id and out_dir) the task writes into out_dir directly, as a local pool
    worker would, and None comes back for the files."""
    import ray

    here = ray.get_runtime_context().get_node_id() == home[0]
    with tempfile.TemporaryDirectory(prefix="handdata-task-") as folder:
        folder = Path(folder)
        job = land(job, files, folder / "scratch")
        if here:
            return task(job, Path(home[1]))[0], None
        result, outputs = task(job, folder / "out")
        return result, {name: (folder / "out" / name).read_bytes() for name in outputs}


def run_tasks(task: Callable, jobs: Iterable, names: Callable[[Any], str], scratch: Path | None, out_dir: Path,
              address: str | None, on_done: Callable[[Any], None] | None = None) -> Iterator[tuple[Any, Any]]:
    """Run `task(job, tmp_dir) -> (result, [file names in tmp_dir])` for every job as Ray tasks; yield (job, result)
    as they finish, the files already written into `out_dir`. A task whose worker died is retried once by Ray, then
    reported as a failure of that job (`task.failure(job, message)` builds the result)."""
    ray, head = connect(address)
    try:
        remote = ray.remote(max_retries=1, num_cpus=1)(_run_shipped)
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        limit = IN_FLIGHT_PER_CPU * cpus
        home = (ray.get_runtime_context().get_node_id() if WRITE_IN_PLACE_ON_HEAD_NODE else "", str(out_dir))
        queue = iter(jobs)  # pulled as capacity frees: at most `limit` jobs' arguments exist at once
        pending: dict = {}
        out_dir.mkdir(parents=True, exist_ok=True)
        more = True
        while more or pending:
            while more and len(pending) < limit:
                job = next(queue, None)
                if job is None:
                    more = False
                    break
                shipped, files = ship(job, scratch) if scratch is not None else (job, {})
                pending[remote.remote(task, shipped, files, home)] = job
            if not pending:
                break
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                job = pending.pop(ref)
                try:
                    result, outputs = ray.get(ref)
                except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError) as exc:
                    log.warning("%s: the Ray worker died (%s)", names(job), type(exc).__name__)
                    yield job, task.failure(job, WORKER_DIED + " (twice: Ray retried it once)")
                    continue
                except ray.exceptions.RayTaskError as exc:
                    cause = exc.cause if isinstance(getattr(exc, "cause", None), BaseException) else exc
                    if isinstance(cause, (HanddataError, EnvironmentFailure)):
                        raise cause from None
                    raise
                for name, data in (outputs or {}).items():  # None: written in place on this node
                    (out_dir / name).write_bytes(data)
                if on_done is not None:
                    on_done(result)
                yield job, result
    finally:
        if head is not None:
            ray.shutdown()
            head.close()
