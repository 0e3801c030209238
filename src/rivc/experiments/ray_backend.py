"""Run a grid's runs as Ray tasks (``rivc experiment ... --ray ADDRESS``, extra ``cluster``).

``ADDRESS`` is ``local`` (start a Ray instance on this machine with one CPU per core, shut
down afterwards) or the address of a running cluster (``HOST:PORT`` of its head, as printed
by ``ray start --head``; ``auto`` finds one started on this machine), which is only connected
to and disconnected from, never stopped.

Every run is one task asking for one CPU, so the cluster runs as many at a time as it has
CPUs; each run is single-threaded like the local workers. The tasks train or resume their run
directory *themselves*, writing into ``OUT`` at the same absolute path as on this machine:

* on a cluster of several machines ``OUT`` must be a **shared filesystem** (NFS, ...)
  mounted at the same path on every node, or the runs land on whichever node ran them and
  neither the grid nor the report finds them;
* every node needs ``rivc`` (and its dependencies) importable by the Python that runs its
  Ray workers: the tasks import :func:`rivc.experiments.grid.run_one` by name, only the small
  :class:`~rivc.experiments.grid.RunSpec` and the path travel with them.

A failed run does not stop the others: it is logged, and once every run has ended the grid
raises :class:`RuntimeError` naming the failed runs, which a second invocation resumes.
Interrupting the grid cancels the tasks not finished yet.
"""

from __future__ import annotations

import logging
import os
import socket
from pathlib import Path
from types import ModuleType

from rivc.extras import require


def run_on_ray(todo: list, out: Path, address: str, bar) -> None:
    """Run every :class:`~rivc.experiments.grid.RunSpec` of ``todo`` into ``out`` on the Ray
    cluster at ``address`` (``'local'``: a new one here), reporting each finished run to
    ``bar`` (``grid._Progress``); raise :class:`RuntimeError` if any failed."""
    ray = require("ray", "cluster", purpose="rivc experiment --ray")
    _connect(ray, address)
    try:
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if cpus < 1:
            raise RuntimeError(f"the Ray cluster at {address} has no CPUs to run on")
        bar.workers = cpus
        bar.log(f"Ray cluster at {address}: {cpus} CPU(s)")
        failed = _run_tasks(ray, todo, str(Path(out).resolve()), bar, cpus)
    finally:
        ray.shutdown()  # stops a 'local' instance, only disconnects from a cluster
    if failed:
        raise RuntimeError(f"{len(failed)} run(s) failed: {', '.join(failed)}; run the "
                           "command again to resume them")


def _connect(ray: ModuleType, address: str) -> None:
    """Start a new Ray instance here (``'local'``) or join the cluster at ``address``."""
    if ray.is_initialized():
        raise RuntimeError("Ray is initialised already in this process; rivc connects "
                           "itself, to the --ray address")
    quiet = {"logging_level": logging.WARNING, "log_to_driver": False,
             "configure_logging": True}
    if address == "local":
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        # 'local' forces a new instance: None would join one found on this machine
        ray.init(address="local", num_cpus=os.cpu_count() or 1, include_dashboard=False,
                 **quiet)
        return
    _check_reachable(address)
    try:
        ray.init(address=address, **quiet)
    except ConnectionError as e:
        hint = "" if os.environ.get("RAY_AUTH_MODE") else (
            "; if the cluster uses token authentication, set RAY_AUTH_MODE=token (and "
            "RAY_AUTH_TOKEN, or the cluster's token in ~/.ray/auth_token): Ray sends its "
            "token only to a cluster it found itself ('auto')")
        raise ConnectionError(f"{e}{hint}") from e


def _check_reachable(address: str, timeout: float = 10.0) -> None:
    """Fail fast when nothing listens at ``HOST:PORT`` (Ray itself retries for minutes)."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "://" in address:
        return  # 'auto', 'ray://...': Ray's to resolve
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as e:
        raise ConnectionError(f"no Ray cluster answers at {address} ({e}); start one with "
                              "`ray start --head`, or use --ray local") from None


def _run_tasks(ray: ModuleType, todo: list, out: str, bar, cpus: int) -> list[str]:
    """Submit one task per run, report them as they end; the names of the failed runs."""
    from rivc.experiments.grid import run_one

    task = ray.remote(num_cpus=1)(run_one)
    names = {task.remote(spec, out): spec.name for spec in todo}
    pending = list(names)
    failed: list[str] = []
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            ref = done[0]
            try:
                result = ray.get(ref)
            except Exception as e:  # one broken run must not stop the others
                failed.append(names[ref])
                bar.log(f"FAILED {names[ref]}: {_reason(e)}")
                continue
            bar.finished(result, running=min(len(pending), cpus))
    finally:
        for ref in pending:  # interrupted: the runs resume on the next invocation
            ray.cancel(ref)  # a KeyboardInterrupt in the task, like Ctrl-C locally
    return failed


def _reason(e: BaseException) -> str:
    """The run's own exception when Ray wraps it (``RayTaskError``), else ``e`` itself."""
    cause = getattr(e, "cause", None)
    if isinstance(cause, BaseException):
        return f"{type(cause).__name__}: {cause}"
    return f"{type(e).__name__}: {e}"
