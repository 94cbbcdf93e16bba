"""Scale-out on Ray: items of a job (the `bop` runner's images, training-data parts) on a pool
of long-lived worker actors, locally or on a cluster.

Why actors and not plain tasks: a job (what every item needs: the dataset, the estimator, the
scorer) is sent to each actor once and keeps what it loads (library objects, the network)
between items, so a worker pays for loading once, not per image. One item is in flight per
actor, so `--workers N` means N busy processes on a laptop and on a cluster alike, and the last
items are not stuck behind a busy worker's queue.

Ray is imported only inside the functions below, never at module level: it is a heavy import
(about a second, and a C++ runtime) and an optional one; `--workers 1`, the default, runs in
process and never imports it. Nothing below the estimator imports this module: code there takes
any object with `map(fn, items)` (`WorkerPool` is one).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import resource
import socket
import sys
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from app.core.errors import AppError
from app.core.validate import positive_int

OBJECT_STORE_BYTES = 200 * 1024**2
"""Ray's shared-memory object store on a local instance: items and results are small (an image
path in, a few poses out), and the machine is shared."""
WORKER_THREADS = 1
"""torch / OpenMP threads per worker: N single-threaded workers on N cores do not oversubscribe
them (the in-process path keeps its own setting)."""
READY_TIMEOUT_S = 300.0
"""How long the workers may take to start (12 s on this loaded machine) before the pool gives up:
actors that ask for more CPUs than a cluster has would wait for ever."""
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class WorkerLost(AppError):
    """A worker process died or its node went away; what was finished before is kept."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The scale-out flags, one definition for every command that can run on Ray."""
    g = parser.add_argument_group("scale-out (Ray)")
    g.add_argument("--workers", type=positive_int, default=None, metavar="N",
                   help="N parallel worker processes on Ray (default 1: in this process, without Ray; with "
                        "--ray-address: one per CPU of the cluster)")
    g.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="join a running Ray cluster instead of starting a local instance: 'auto' (the cluster "
                        "this machine belongs to), HEAD:6379 or ray://HEAD:10001 (see README, Running on a cluster)")


def requested(args: argparse.Namespace) -> bool:
    """Whether the flags ask for Ray (more than one worker, or a cluster to join)."""
    return getattr(args, "ray_address", None) is not None or (getattr(args, "workers", None) or 1) > 1


@contextlib.contextmanager
def pool_from_args(args: argparse.Namespace, progress: bool = True) -> Iterator[WorkerPool | None]:
    """The pool the flags ask for, closed on exit; None for the in-process path."""
    if not requested(args):
        yield None
        return
    with WorkerPool(args.workers, args.ray_address, progress=progress) as pool:
        yield pool


class WorkerPool:
    """N Ray actors running the items of one job after another; see the module docstring.

    `startup_s`: seconds from `ray.init` until every worker had started (imports included).
    """

    def __init__(self, workers: int | None = None, address: str | None = None, threads: int = WORKER_THREADS,
                 progress: bool = True):
        try:
            import ray  # here, not at the top: a heavy, optional import that --workers 1 never pays for
        except ImportError:
            raise AppError("--workers / --ray-address need Ray: `make setup` installs it (or pip install ray)") from None

        self.address, self.progress = address, progress
        t0 = time.perf_counter()
        env = {k: str(threads) for k in THREAD_ENV}
        self._owns_ray = not ray.is_initialized()
        if self._owns_ray:
            kw: dict = {"include_dashboard": False, "logging_level": "ERROR", "log_to_driver": True}
            if address is None:
                # Workers import what this process imports: this checkout's `app` (not another
                # one installed in the environment) and the caller's own modules (the tests').
                root = str(Path(__file__).resolve().parents[2])
                paths = [root, *(p for p in sys.path if p and os.path.isdir(p))]
                env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(paths))
                kw.update(num_cpus=workers, object_store_memory=OBJECT_STORE_BYTES)
            if address is not None:
                _probe(address)
            try:
                ray.init(address=address, runtime_env={"env_vars": env}, **kw)
            except Exception as e:  # ConnectionError, TimeoutError, RuntimeError, ValueError, grpc's ...
                with contextlib.suppress(Exception):
                    ray.shutdown()
                where = f"the Ray cluster at {address!r}" if address else "a local Ray instance"
                raise AppError(f"cannot reach {where}: {_one_line(e)}") from None
        if workers is None:
            workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self.workers = int(workers)
        actor = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(_Worker)
        self._actors = [actor.remote(threads) for _ in range(self.workers)]
        try:
            self.worker_pids = ray.get([a.ready.remote() for a in self._actors], timeout=READY_TIMEOUT_S)
        except ray.exceptions.GetTimeoutError:
            cpus = ray.cluster_resources().get("CPU", 0)
            self.close()
            raise AppError(f"{self.workers} Ray workers did not all start within {READY_TIMEOUT_S:.0f} s (the "
                           f"cluster has {cpus:g} CPUs, each worker takes one); ask for fewer --workers") from None
        except Exception as e:
            self.close()
            raise AppError(f"Ray workers did not start: {_one_line(e)}") from None
        self.startup_s = time.perf_counter() - t0

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def imap(self, job: Callable, items: Iterable, desc: str | None = None) -> Iterator[tuple[int, object]]:
        """(index, job(item)) for every item, in the order they finish.

        An exception raised by the job is raised here as it was (an `AppError` keeps its one-line
        message); a worker that dies raises `WorkerLost`. Either way the items that finished
        before have been yielded.
        """
        import ray
        from ray.exceptions import RayTaskError
        from tqdm import tqdm

        todo = deque(enumerate(items))
        if not todo:
            return
        token = uuid.uuid4().hex
        job_ref = ray.put(job)
        live = list(self._actors)
        for a in live:
            a.load.remote(token, job_ref)
        pending: dict = {}

        def submit(a) -> None:
            if todo:
                i, item = todo.popleft()
                pending[a.run.remote(token, item)] = (i, a)

        bar = tqdm(total=len(todo), desc=desc, unit="task", disable=not (self.progress and desc))
        try:
            for a in live:
                submit(a)
            while pending:
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                i, a = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except RayTaskError as e:
                    cause = getattr(e, "cause", None)
                    if isinstance(cause, AppError):
                        raise AppError(str(cause)) from None
                    raise
                except ray.exceptions.RayError as e:
                    raise WorkerLost(f"a Ray worker died ({type(e).__name__}: {_one_line(e)})") from None
                submit(a)
                bar.update(1)
                yield i, result
        finally:
            bar.close()
            for a in live:
                with contextlib.suppress(Exception):
                    a.drop.remote(token)

    def map(self, job: Callable, items: Iterable, desc: str | None = None) -> list:
        """[job(item) for item in items], computed on the workers."""
        items = list(items)
        out: list = [None] * len(items)
        for i, r in self.imap(job, items, desc):
            out[i] = r
        return out

    def peak_rss_mb(self) -> list[float]:
        """Peak resident memory of each worker process so far, MiB."""
        import ray

        return ray.get([a.peak_rss_mb.remote() for a in self._actors])

    def close(self) -> None:
        import ray

        for a in getattr(self, "_actors", []):
            with contextlib.suppress(Exception):
                ray.kill(a)
        self._actors = []
        if self._owns_ray:
            with contextlib.suppress(Exception):
                ray.shutdown()


class _Worker:
    """One Ray worker process: holds the jobs sent to it and runs their items."""

    def __init__(self, threads: int):
        import torch

        torch.set_num_threads(max(1, threads))
        self._jobs: dict[str, Callable] = {}

    def ready(self) -> int:
        return os.getpid()

    def load(self, token: str, job: Callable) -> None:
        self._jobs[token] = job

    def run(self, token: str, item):
        return self._jobs[token](item)

    def drop(self, token: str) -> None:
        self._jobs.pop(token, None)

    def peak_rss_mb(self) -> float:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _probe(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast on an address nobody listens at: `ray.init` would retry it for minutes."""
    if address == "auto":
        return  # Ray finds the local cluster's address itself, and says at once if there is none
    rest = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = rest.rpartition(":")
    if not sep:
        host, port = rest, "10001" if address.startswith("ray://") else "6379"
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except (OSError, ValueError) as e:
        raise AppError(f"cannot reach the Ray cluster at {address!r} ({_one_line(e)}); is `ray start --head` "
                       "running there, and is the port open?") from None


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return text[:300] + ("..." if len(text) > 300 else "")
