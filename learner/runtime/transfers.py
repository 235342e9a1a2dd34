"""The bytes a process moves, counted where it moves them: host to device, device to host, and in from another
process (Ray arguments, returns and object references). Every pipeline's costs on an accelerator show on a CPU
too: a run writes its processes' counts beside its metrics (`RUN_DIR/transfers.json`, per process), and
`benchmarks/transfers.py` divides them by the evaluations.

The counts are this process's, since it started (`counts()`); a Ray actor answers them through its
`transfers()` method. `program_counts` shows a program's other GPU costs on a CPU too: the ops and the blocking
predicate reads of one call, counted in its trace.
"""

from __future__ import annotations

import threading

import jax
import numpy as np

TO_DEVICE, TO_HOST, FROM_PROCESS = "to_device", "to_host", "from_process"
_counts = {TO_DEVICE: 0, TO_HOST: 0, FROM_PROCESS: 0}
_calls = {TO_DEVICE: 0, TO_HOST: 0, FROM_PROCESS: 0}
_lock = threading.Lock()


def nbytes(tree) -> int:
    """The bytes of a pytree's arrays (host or device)."""
    return int(sum(np.asarray(x).nbytes if not hasattr(x, "nbytes") else x.nbytes for x in jax.tree.leaves(tree)))


def count(kind: str, tree) -> None:
    """Add `tree`'s bytes to this process's count of `kind`."""
    size = nbytes(tree)
    with _lock:
        _counts[kind] += size
        _calls[kind] += 1


def to_host(tree):
    """`jax.device_get(tree)`, counted."""
    host = jax.device_get(tree)
    count(TO_HOST, host)
    return host


def to_device(tree, device=None):
    """`jax.device_put(tree, device)`, counted."""
    count(TO_DEVICE, tree)
    return jax.device_put(tree, device)


def counts() -> dict[str, int]:
    """This process's bytes (and calls, `KIND_calls`) so far."""
    with _lock:
        return {**_counts, **{f"{k}_calls": v for k, v in _calls.items()}}


def device_name() -> str:
    """The JAX device this process computes on, with its backend: `gpu:0 (NVIDIA H100 80GB HBM3)`, `cpu:0 (cpu)`."""
    device = jax.devices()[0]
    return f"{jax.default_backend()}:{device.id} ({device.device_kind})"


def program_counts(fn, *args) -> dict[str, int]:
    """What one call of `fn(*args)` evaluates, counted in its traced program: `ops`, the primitive operations
    (a GPU runs them as kernels, many fused; a proxy for its dispatches), and `predicate_reads`, the
    conditionals and while-loop tests (on a GPU each is a predicate read on the host, a blocking read). A loop's
    body counts once per iteration: a scan's length, a while loop's as one (its test and one iteration); a
    conditional counts as its test and its costliest branch."""
    from jax.extend import core

    def counts(jaxpr) -> tuple[int, int]:
        ops = reads = 0
        for eqn in jaxpr.eqns:
            name, params = eqn.primitive.name, eqn.params
            if name == "cond":
                branch_ops, branch_reads = max(counts(branch.jaxpr) for branch in params["branches"])
                ops, reads = ops + branch_ops, reads + 1 + branch_reads
            elif name == "while":
                (test_ops, test_reads), (body_ops, body_reads) = (counts(params["cond_jaxpr"].jaxpr),
                                                                  counts(params["body_jaxpr"].jaxpr))
                ops, reads = ops + test_ops + body_ops, reads + 1 + test_reads + body_reads
            elif name == "scan":
                body_ops, body_reads = counts(params["jaxpr"].jaxpr)
                ops, reads = ops + params["length"] * body_ops, reads + params["length"] * body_reads
            else:
                inner = [counts(v.jaxpr if isinstance(v, core.ClosedJaxpr) else v) for v in params.values()
                         if isinstance(v, (core.ClosedJaxpr, core.Jaxpr))]
                ops += sum(o for o, _ in inner) if inner else 1  # a call (jit, custom_jvp) counts its body
                reads += sum(r for _, r in inner)
        return ops, reads

    ops, reads = counts(jax.make_jaxpr(fn)(*args).jaxpr)
    return {"ops": ops, "predicate_reads": reads}
