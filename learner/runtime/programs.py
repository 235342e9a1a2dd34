"""Traced programs kept on disk, so that a process need not trace again what another process traced.

Tracing an MJX episode is slow Python (an ant rollout: ~4 s on a CPU, in every process that builds one: each
evaluator worker, each run, each test), as is tracing the learner's update (~1 s), and JAX's persistent
compilation cache keeps only what comes after it. `cached_jit` keeps the traced program too: the first process
exports it (`jax.export`: StableHLO) to the folder named by $GACQD_TRACED_PROGRAMS, and a later one loads it,
calls it, and has its compile served by the compilation cache. A program's file is named by a hash of all that
fixes it: the caller's `identity` (task, policy, episode length, ...), the arguments' structure, shapes and
dtypes, this project's JAX sources (`archive_store/`, `evaluators/`, `learner/`, their subpackages), the
versions of jax, jaxlib, mujoco and mujoco-mjx, the backend and the JAX settings that change a trace. A loaded
program gives the bits of the one traced; beside `jax.jit`'s it is compiled as another module, so XLA may round
otherwise (seen: a streamed fitness differing in its last bit).

The folder is trusted as the compilation cache is (it holds programs, and each file's output structure is
pickled). Without the variable, or without `flatbuffers` (what jax's serialization needs), `cached_jit` is
`jax.jit`, as it is for a program that cannot be exported; a file that cannot be read is traced again and
rewritten.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.metadata
import logging
import os
import pathlib
import pickle
import tempfile
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

PROGRAMS_ENV = "GACQD_TRACED_PROGRAMS"
_SOURCES = pathlib.Path(__file__).resolve().parents[2]  # the repository's root: its packages' sources
_log = logging.getLogger(__name__)


def cached_jit(fn: Callable, identity: str, donate_argnums: Sequence[int] = ()) -> Callable:
    """`jax.jit(fn, donate_argnums=...)` whose traces are kept in $GACQD_TRACED_PROGRAMS when it names a folder.

    `fn` takes positional pytrees of arrays (None allowed) and returns a pytree of arrays; `identity` must name
    everything `fn` closes over that changes its program (the model, the sizes, the options).
    """
    folder = os.environ.get(PROGRAMS_ENV)
    if not folder or not _serialization_available():
        return jax.jit(fn, donate_argnums=tuple(donate_argnums))
    return _CachedProgram(fn, identity, tuple(donate_argnums), pathlib.Path(folder))


def compiled(program: Callable, *args) -> Callable:
    """`program` (`cached_jit`'s or `jax.jit`'s) for these arguments (arrays or `jax.ShapeDtypeStruct`s), compiled
    now or loaded from the compilation cache: called with arguments of that structure it never compiles again.
    Its `out_info` is the output's tree of `jax.ShapeDtypeStruct`s."""
    if isinstance(program, _CachedProgram):
        return program.compiled(*args)
    return program.lower(*args).compile()


@functools.cache
def _serialization_available() -> bool:
    try:
        import jax._src.export.serialization  # noqa: F401 -- raises ImportError without flatbuffers
    except ImportError:
        _log.info("flatbuffers is not installed: programs are traced in every process")
        return False
    return True


@functools.cache
def _environment_digest() -> str:
    """What fixes a trace besides its function and arguments: the sources, the versions and JAX's settings."""
    digest = hashlib.sha256()
    for package in ("archive_store", "evaluators", "learner"):  # the generation's program traces the mirror too
        for path in sorted((_SOURCES / package).rglob("*.py")):
            digest.update(str(path.relative_to(_SOURCES)).encode())
            digest.update(path.read_bytes())
    for dist in ("jax", "jaxlib", "mujoco", "mujoco-mjx"):
        digest.update(f"{dist}={importlib.metadata.version(dist)}".encode())
    settings = ("jax_enable_x64", "jax_default_matmul_precision", "jax_threefry_partitionable", "jax_default_prng_impl")
    digest.update(repr([jax.default_backend(), jax.devices()[0].device_kind,
                        *(getattr(jax.config, name, None) for name in settings)]).encode())
    return digest.hexdigest()


class _CachedProgram:
    """A jitted program per argument signature, each loaded from its file or traced once and written there."""

    def __init__(self, fn: Callable, identity: str, donate_argnums: tuple[int, ...], folder: pathlib.Path):
        self._fn, self._identity, self._donate, self._folder = fn, identity, donate_argnums, folder
        self._programs: dict = {}

    def __call__(self, *args):
        program, out_tree, leaves = self._compiled_for(args)
        return program(*args) if out_tree is None else jax.tree.unflatten(out_tree, program(*leaves))

    def lower(self, *args):
        """As `jax.jit(fn).lower(*args)` (arrays or `jax.ShapeDtypeStruct`s): `.compile()` compiles it, or loads it
        from the compilation cache, without running it."""
        program, out_tree, leaves = self._compiled_for(args)
        return program.lower(*args) if out_tree is None else program.lower(*leaves)

    def compiled(self, *args) -> Callable:
        """`compiled(self, *args)`: the program for these arguments' signature, compiled ahead."""
        program, out_tree, leaves = self._compiled_for(args)
        if out_tree is None:
            return program.lower(*args).compile()
        return _Unflattened(program.lower(*leaves).compile(), out_tree)

    def _compiled_for(self, args: tuple) -> tuple[Callable, object, list]:
        leaves, in_tree = jax.tree.flatten(args)
        avals = tuple(jax.ShapeDtypeStruct(x.shape, x.dtype) if isinstance(x, jax.ShapeDtypeStruct)
                      else jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)) for x in leaves)
        signature = (in_tree, avals)
        if signature not in self._programs:
            self._programs[signature] = self._program(args, in_tree, avals)
        return (*self._programs[signature], leaves)

    def _program(self, args: tuple, in_tree, avals: tuple) -> tuple[Callable, object]:
        try:
            tree = _tree_key(in_tree)
        except _Unkeyable as err:
            _log.debug("not keeping %s: its argument tree holds %s", self._identity, err)
            return jax.jit(self._fn, donate_argnums=self._donate), None
        key = hashlib.sha256(repr((_environment_digest(), self._identity, tree, avals)).encode()).hexdigest()
        path = self._folder / f"{key[:40]}.jaxexport"
        loaded = _read(path)
        if loaded is None:
            try:
                loaded = self._trace(in_tree, avals)
            except Exception as err:  # noqa: BLE001 -- e.g. a custom call that jax.export does not serialize
                _log.warning("%s not exported (%s: %s): traced in every process", self._identity[:80],
                             type(err).__name__, err)
                return jax.jit(self._fn, donate_argnums=self._donate), None
            _write(path, *loaded)
        exported, out_tree = loaded
        # the donated arguments' leaves, in the flat argument list
        counts = [len(jax.tree.leaves(a)) for a in args]
        starts = [sum(counts[:i]) for i in range(len(args))]
        donated = tuple(j for i in self._donate for j in range(starts[i], starts[i] + counts[i]))
        return jax.jit(exported.call, donate_argnums=donated), out_tree

    def _trace(self, in_tree, avals: tuple):
        out_trees = []

        def flat(*leaves):
            out_leaves, out_tree = jax.tree.flatten(self._fn(*jax.tree.unflatten(in_tree, leaves)))
            out_trees.append(out_tree)
            return out_leaves

        exported = jax.export.export(jax.jit(flat))(*avals)
        return exported, out_trees[0]


class _Unflattened:
    """A compiled program of flat leaves, called with the arguments' trees and returning the output's tree."""

    def __init__(self, executable, out_tree):
        self._executable, self._out_tree = executable, out_tree
        self.out_info = jax.tree.unflatten(out_tree, executable.out_info)

    def __call__(self, *args):
        return jax.tree.unflatten(self._out_tree, self._executable(*jax.tree.leaves(args)))


class _Unkeyable(Exception):
    """A tree whose node data has no stable text (an object printed by its address)."""


def _tree_key(tree) -> str:
    """A text of a tree's structure that is the same in every process: its node types, node data and leaves
    (the tree's own repr and pickle are not: MJX's node data print as object addresses and pickle by sharing)."""
    node = tree.node_data()
    if node is None:
        return "*"
    kind, data = node
    children = ",".join(_tree_key(child) for child in tree.children())
    return f"{kind.__module__}.{kind.__qualname__}[{_node_data_key(data)}]({children})"


def _node_data_key(data) -> str:
    if isinstance(data, (tuple, list)):
        return f"{type(data).__name__}({','.join(_node_data_key(x) for x in data)})"
    array = getattr(data, "array", data)  # MJX wraps the static arrays of its pytrees (contact geoms) for hashing
    if isinstance(array, np.ndarray):
        return f"array({array.dtype},{array.shape},{hashlib.sha256(np.ascontiguousarray(array).data).hexdigest()})"
    text = repr(data)
    if " at 0x" in text:
        raise _Unkeyable(text)
    return text


def _read(path: pathlib.Path):
    """(exported, out_tree) from `path`, or None if it is missing or unreadable."""
    try:
        with open(path, "rb") as f:
            out_tree, blob = pickle.load(f)
        return jax.export.deserialize(blob), out_tree
    except FileNotFoundError:
        return None
    except Exception as err:  # noqa: BLE001 -- a torn or foreign file is traced again and rewritten
        _log.warning("traced program %s unreadable (%s: %s): tracing it again", path, type(err).__name__, err)
        return None


def _write(path: pathlib.Path, exported, out_tree) -> None:
    """Write atomically (temp file, rename): readers see the whole file or none; a failure costs only the cache."""
    temp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, temp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
        with os.fdopen(fd, "wb") as f:
            pickle.dump((out_tree, exported.serialize()), f)
        os.replace(temp, path)
    except Exception as err:  # noqa: BLE001 -- an unwritable folder or a tree that cannot be pickled
        _log.warning("traced program not kept in %s (%s: %s)", path.parent, type(err).__name__, err)
        if temp is not None:
            with contextlib.suppress(OSError):
                os.unlink(temp)
