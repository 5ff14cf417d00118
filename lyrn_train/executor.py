"""Where the embarrassingly parallel work runs: data generation shards, DAgger scenes, closed-loop and
fault-campaign trajectories, on a local process pool (the default) or on a Ray cluster.

Every such job has one shape: ``init(*init_args)`` once in each worker (build a simulator, load a policy
into the worker's module state) and ``fn(item)`` for each item, each item carrying its own seed.
``Executor.imap_unordered`` yields the results as they finish; callers key them by shard or trajectory
index, so the executor and the number of workers never change a result, only when it arrives.

- ``pool``: ``multiprocessing`` with the fork start method (one worker runs in this process).
- ``ray``: one Ray actor per worker (1 CPU each); ``address`` names the cluster (``"auto"`` for a
  local ``ray start --head``, ``"ray://HOST:10001"`` for a remote head), else ``RAY_ADDRESS`` or a
  Ray instance started here. An instance that is already initialised in this process is used as it is.
  Each node needs this lyrn installed (``pip install 'lyrn[cluster]'``). No shared file system is
  needed: the input files a job names (``files``, e.g. the ONNX model a DAgger or evaluation worker
  loads) travel through the object store and are written where a worker node lacks them (at the same
  path, relative to the worker's directory when relative), and results travel back the same way.
"""

from __future__ import annotations

import contextlib
import hashlib
import multiprocessing as mp
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import click

EXECUTORS = ("pool", "ray")


@dataclass(frozen=True)
class ExecutorConfig:
    kind: str = "pool"  # one of EXECUTORS
    workers: int = 1  # processes (pool) or actors (ray)
    address: str | None = None  # ray only: the cluster to join

    def __post_init__(self):
        if self.kind not in EXECUTORS:
            raise ValueError(f"ExecutorConfig.kind must be one of {EXECUTORS}, got {self.kind!r}")
        if self.workers < 1:
            raise ValueError(f"ExecutorConfig.workers must be >= 1, got {self.workers}")
        if self.address is not None and self.kind != "ray":
            raise ValueError(f"ExecutorConfig.address is for the ray executor, got kind {self.kind!r}")

    def record(self) -> dict:
        """The JSON form results carry (``executor``, ``workers``, ``address``)."""
        return {"executor": self.kind, "workers": self.workers, "address": self.address}


class Executor(ABC):
    def __init__(self, cfg: ExecutorConfig):
        self.cfg = cfg

    @property
    def workers(self) -> int:
        return self.cfg.workers

    @abstractmethod
    def imap_unordered(
        self, init: Callable, init_args: tuple, fn: Callable, items: Iterable, files: tuple = ()
    ) -> Iterator:
        """``fn(item)`` for every item, each worker set up by ``init(*init_args)``, in completion order;
        ``files``: paths the workers read (they exist here). Closing the iterator
        (``contextlib.closing``) stops the workers."""


class PoolExecutor(Executor):
    def imap_unordered(self, init, init_args, fn, items, files=()):
        items = list(items)
        if self.workers <= 1:
            init(*init_args)
            for item in items:
                yield fn(item)
            return
        pool = mp.get_context("fork").Pool(self.workers, initializer=init, initargs=init_args)
        finished = False
        try:
            yield from pool.imap_unordered(fn, items)
            finished = True
        finally:
            pool.close() if finished else pool.terminate()  # workers exit on their own once done
            pool.join()


class _RayWorker:
    """A Ray actor's body: the job's input files, its worker state, then ``fn`` per item."""

    def __init__(self, init, init_args, fn, files: dict):
        import ray

        for path, ref in files.items():
            _materialize(Path(path), ray.get(ref))
        init(*init_args)
        self.fn = fn

    def run(self, item):
        return self.fn(item)


def _materialize(path: Path, data: bytes) -> None:
    """Make ``path`` hold ``data`` (left alone when it does already)."""
    if path.is_file() and hashlib.sha256(path.read_bytes()).digest() == hashlib.sha256(data).digest():
        return
    from lyrn_runtime.atomic import atomic_write_bytes

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, data)


def import_ray():
    """The ``ray`` module; an ``ImportError`` naming the ``lyrn[cluster]`` extra when it is absent."""
    try:
        import ray
    except ImportError as e:
        raise ImportError(
            "ray is not installed (needed by --executor ray): pip install 'lyrn[cluster]'", name="ray"
        ) from e
    return ray


class RayExecutor(Executor):
    def imap_unordered(self, init, init_args, fn, items, files=()):
        ray = import_ray()
        from ray.util import ActorPool

        if not ray.is_initialized():
            ray.init(address=self.cfg.address, include_dashboard=False, log_to_driver=False)
        blobs = {str(p): ray.put(Path(p).read_bytes()) for p in files}
        worker = ray.remote(num_cpus=1)(_RayWorker)
        actors = [worker.remote(init, init_args, fn, blobs) for _ in range(self.workers)]
        try:
            yield from ActorPool(actors).map_unordered(lambda a, item: a.run.remote(item), list(items))
        finally:
            for a in actors:
                ray.kill(a)


def make_executor(cfg: ExecutorConfig | None = None, workers: int | None = None) -> Executor:
    """The executor of ``cfg`` (default: the local pool with ``workers`` processes)."""
    if cfg is None:
        cfg = ExecutorConfig(workers=ExecutorConfig.workers if workers is None else max(1, workers))
    return RayExecutor(cfg) if cfg.kind == "ray" else PoolExecutor(cfg)


def run_unordered(executor: Executor, init, init_args, fn, items, files: tuple = ()) -> contextlib.closing:
    """``contextlib.closing(executor.imap_unordered(...))``: a ``with`` block that stops the workers on
    any exit."""
    return contextlib.closing(executor.imap_unordered(init, init_args, fn, items, files))


def executor_options(f):
    """The ``--executor`` and ``--address`` options of a command that also has ``--workers``."""
    f = click.option(
        "--address",
        default=ExecutorConfig.address,
        help="Ray cluster to join with --executor ray: 'auto' (a local 'ray start --head'), "
        "'ray://HOST:10001' (a remote head) [default: RAY_ADDRESS, else a Ray instance started here].",
    )(f)
    return click.option(
        "--executor",
        type=click.Choice(EXECUTORS),
        default=ExecutorConfig.kind,
        show_default=True,
        help="Where the workers run: local processes, or Ray actors (1 CPU each; needs lyrn[cluster]).",
    )(f)


def executor_from_options(executor: str, workers: int, address: str | None) -> Executor:
    """The executor of a command's ``--executor``, ``--workers`` and ``--address``."""
    try:
        return make_executor(ExecutorConfig(kind=executor, workers=workers, address=address))
    except ValueError as e:
        raise click.UsageError(str(e)) from None
