"""onnxruntime settings of the policy's network (``OrtOptions``) and the ``SessionOptions`` they make.

One small model at batch 1 on a few CPU cores; ``lyrn bench --compare`` measures each setting against
these defaults in one interleaved run (``lyrn_runtime/bench_compare.py``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum


class Feed(str, Enum):
    """How ``Policy.infer`` hands the frame to onnxruntime: fresh arrays every frame (``run``), a
    pre-allocated input written in place (``buffer``), or pre-allocated inputs and outputs bound once
    (``binding``, onnxruntime's I/O binding)."""

    RUN = "run"
    BUFFER = "buffer"
    BINDING = "binding"


@dataclass(frozen=True)
class OrtOptions:
    """onnxruntime settings of the policy's network: one small model at batch 1 on a few CPU cores.
    ``lyrn bench --compare`` measures each against these defaults in one interleaved run."""

    spinning: bool = True  # intra-op workers spin between operators instead of sleeping
    spin_us: int = -1  # us a worker spins before it sleeps; -1 = onnxruntime's spin count
    spin_backoff: int = 1  # max pause doubling between a spinning worker's polls (a power of two)
    stop_spinning: bool = False  # workers stop spinning as soon as a run ends (force_spinning_stop)
    mem_pattern: bool = True  # reuse the first run's memory plan (SessionOptions.enable_mem_pattern)
    pin_threads: bool = False  # pin the intra-op workers to the 2nd, 3rd, ... allowed CPU (thread_affinities)
    block_base: int = 0  # onnxruntime's dynamic_block_base (work split into shrinking blocks); 0 = off
    parallel: bool = False  # ORT_PARALLEL: independent branches on inter-op threads (as many as intra-op)
    feed: Feed = Feed.RUN

    def __post_init__(self):
        if not 0 <= int(self.block_base) <= 64:
            raise ValueError(f"block_base must be in [0, 64], got {self.block_base}")
        if not -1 <= int(self.spin_us) <= 10**6:
            raise ValueError(f"spin_us must be -1 or in [0, 1e6] us, got {self.spin_us}")
        b = int(self.spin_backoff)
        if not 1 <= b <= 1024 or b & (b - 1):
            raise ValueError(f"spin_backoff must be a power of two in [1, 1024], got {self.spin_backoff}")
        object.__setattr__(self, "feed", Feed(self.feed))


def thread_affinities(threads: int, cpus: Sequence[int] | None = None) -> str:
    """onnxruntime's ``intra_op_thread_affinities`` string pinning the ``threads - 1`` intra-op workers to
    the 2nd, 3rd, ... of ``cpus`` (0-based CPU ids, default: this process's allowed CPUs); onnxruntime
    numbers processors from 1 and never pins the caller's thread, which runs worker 0's share."""
    cpus = sorted(os.sched_getaffinity(0)) if cpus is None else list(cpus)
    if threads > len(cpus):
        raise ValueError(f"cannot pin {threads} threads to {len(cpus)} CPUs {cpus}")
    return ";".join(str(c + 1) for c in cpus[1:threads])


def make_session_options(threads: int, options: OrtOptions | None = None):
    """onnxruntime ``SessionOptions`` for ``threads`` intra-op threads and ``options`` (default
    ``OrtOptions()``): all graph optimisations, sequential execution, the memory arena."""
    import onnxruntime as ort

    if int(threads) < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    o = OrtOptions() if options is None else options
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_PARALLEL if o.parallel else ort.ExecutionMode.ORT_SEQUENTIAL
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = int(threads) if o.parallel else 1
    so.enable_mem_pattern = o.mem_pattern
    so.enable_cpu_mem_arena = True
    so.log_severity_level = 3
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if o.spinning else "0")
    if o.spin_us >= 0:
        so.add_session_config_entry("session.intra_op.spin_duration_us", str(int(o.spin_us)))
    if o.spin_backoff > 1:
        so.add_session_config_entry("session.intra_op.spin_backoff_max", str(int(o.spin_backoff)))
    if o.stop_spinning:
        so.add_session_config_entry("session.force_spinning_stop", "1")
    if o.parallel:
        so.add_session_config_entry("session.inter_op.allow_spinning", "1" if o.spinning else "0")
    if o.pin_threads and threads > 1:
        so.add_session_config_entry("session.intra_op_thread_affinities", thread_affinities(int(threads)))
    if o.block_base > 0:
        so.add_session_config_entry("session.dynamic_block_base", str(int(o.block_base)))
    return so
