"""How the package compiles its programs (:func:`jit`), and compiled and traced programs kept on disk between
processes.

JAX's persistent compilation cache keeps what XLA compiled, but a new process still traces every program again
before it can look the compilation up: for a 100-frame ``reconstruct`` that is most of a second run's start (the
solver, traced through the forward model's ``jacfwd``). :func:`persistent_jit` also keeps the traced program, as
a serialized ``jax.export.Exported`` in ``programs/`` beside the compilation cache, keyed by everything its trace
depends on; a later process loads it instead of tracing, and its compilation from the cache.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import functools
import hashlib
import inspect
import os
import platform
import types
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

PROGRAMS_FOLDER = "programs"
"""The folder under the compilation cache where :func:`persistent_jit` keeps its traced programs."""
_FORMAT = "softshape-programs/1"

_VERSIONED = ("softshape_jax", "jax", "jaxlib", "numpy", "builtins")
"""Packages whose code the key covers (the package's source digest, the versions): their functions may be static."""

_programs_kept = contextvars.ContextVar("programs_kept", default=True)

COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
"""XLA options of the package's compiled programs (:func:`jit`). XLA:CPU's MLIR fusion emitters, its default,
take about twice the processor time to compile the reconstruction and run its Jacobians slower (measured on 2
cores, ``pwc2``, 100 frames, emitters on against off: the bench's cold compile 12.7-13.0 s against 9.1-9.5 s, the warm
batch 29.9-30.6 ms against 26.0-28.5 ms, final costs equal to 2e-14; ``poly2`` warm within 5 %). Other backends
ignore a CPU option."""


def jit(function: Callable | None = None, **options: Any) -> Callable:
    """``jax.jit(function, **options)``, compiled with :data:`COMPILER_OPTIONS` where it runs as a program of its
    own (:class:`_Compiled`). Every program of the package is made by it; a decorator, with or without options."""
    if function is None:
        return functools.partial(jit, **options)
    return _Compiled(function, options)


class _Compiled:
    """A jitted function with :data:`COMPILER_OPTIONS`, and without them where it is traced into another program
    (JAX takes compiler options only at the top level) or where this XLA lacks one of them. Attributes not its
    own (``lower``, ``_cache_size``, ...) are the top-level program's."""

    def __init__(self, function: Callable, options: dict):
        import jax

        functools.update_wrapper(self, function)
        self._tuned = jax.jit(function, compiler_options=COMPILER_OPTIONS, **options)
        self._plain = jax.jit(function, **options)

    def __call__(self, *args, **kwargs):
        import jax

        leaves = jax.tree_util.tree_leaves((args, kwargs))
        if self._tuned is not None and not any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
            try:
                return self._tuned(*args, **kwargs)
            except ValueError as error:  # traced into another program, from constant arguments (``eval_shape``)
                if "top-level" not in str(error):
                    raise
            except jax.errors.JaxRuntimeError as error:
                if "compile option" not in str(error):
                    raise
                self._tuned = None  # an XLA without the option: every call compiles plainly from now on
        return self._plain(*args, **kwargs)

    def __get__(self, instance, owner=None):
        """As a method: the instance is the first argument (a pytree, like any other)."""
        return self if instance is None else functools.partial(self, instance)

    def __getattr__(self, name):
        if name in ("_tuned", "_plain"):  # (before __init__ has set them)
            raise AttributeError(name)
        return getattr(self._tuned if self._tuned is not None else self._plain, name)


def use_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Keep JAX's compiled programs in a persistent cache, so that a later process loads them instead of
    compiling (a cold ``reconstruct`` spends most of its first seconds compiling), and the reconstruction's traced
    programs beside them (:func:`persistent_jit`), so that it does not trace them again either.

    ``path`` defaults to ``$SOFTSHAPE_CACHE_DIR``, else ``$XDG_CACHE_HOME/softshape-jax`` (``~/.cache/...``);
    ``$SOFTSHAPE_CACHE_DIR`` set empty turns the cache off. The setting is JAX's and process-wide. Returns the
    cache folder, or None when it is off. Every compiled program is kept, however quick its compile. The
    ``softshape`` command calls this for every run.
    """
    if path is None:
        default = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "softshape-jax"
        path = os.environ.get("SOFTSHAPE_CACHE_DIR", str(default))
    if not str(path):
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    # Every program, not only those that took JAX's default second to compile: otherwise a warm 100-frame
    # reconstruct recompiles some 190 small ones (11 s of compiling on a loaded 2-core machine, 2 s to load them).
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return Path(path)


@contextlib.contextmanager
def programs_kept(kept: bool) -> Iterator[None]:
    """Within the block, :func:`persistent_jit` programs are traced as plain ``jax.jit`` ones (``False``: to
    inspect their jaxprs, say) or kept on disk where the compilation cache is on (``True``, the default)."""
    token = _programs_kept.set(kept)
    try:
        yield
    finally:
        _programs_kept.reset(token)


def persistent_jit(function: Callable | None = None, *, static_argnames: tuple[str, ...] = ()) -> Callable:
    """:func:`jit` ``(function, static_argnames=...)`` whose traced program is also kept on disk.

    Where JAX's persistent compilation cache is on (:func:`use_compilation_cache`) and one device is visible,
    the first trace of each signature in a process looks for the program in ``programs/`` beside the cache, keyed
    by the package's source, the Python, JAX and numpy versions, the backend, the function, its static arguments and the
    structure (static fields included), shapes and dtypes of the others; it is exported there
    (``jax.export``) when missing. Elsewhere, and for programs nested in one being exported, it is ``jax.jit``.
    Calls within a process are ``jax.jit``'s: traced once per signature, then dispatched from its cache.

    A kept program is not differentiable: use it for the top-level programs of a pipeline (the reconstruction's
    stages), not for functions that callers transform.
    """
    if function is None:
        return functools.partial(persistent_jit, static_argnames=static_argnames)
    import jax

    signature = inspect.signature(function)

    @functools.wraps(function)
    def traced(*args, **kwargs):
        arguments = signature.bind(*args, **kwargs).arguments
        statics = {name: arguments.pop(name) for name in static_argnames if name in arguments}

        def flat(*leaves):
            return function(**jax.tree_util.tree_unflatten(tree, leaves), **statics)

        leaves, tree = jax.tree_util.tree_flatten(arguments)
        return _kept_call(function, lambda: statics, tree, leaves, flat, lambda: function(*args, **kwargs))

    return jit(traced, static_argnames=static_argnames)


def baked_program(function: Callable, constants: tuple, **statics: Any) -> Callable:
    """:func:`jit` of ``lambda *args: function(*constants, *args, **statics)``: the ``constants`` (pytrees of
    arrays) are baked into the program, where XLA folds them (measured for the ``Tracker``'s step on 2 cores:
    0.47-0.51 against 0.53-0.56 ms a step with them passed as arguments), and its traced program is kept on disk
    like :func:`persistent_jit`'s, keyed by the constants' values too (each leaf's type, weak type, dtype, shape
    and bytes; ``function`` must be a module's own, by name). A later process loads it instead of tracing it."""
    import jax

    def closed(*args):
        return function(*constants, *args, **statics)

    def baked(*args):
        leaves, tree = jax.tree_util.tree_flatten(args)

        def flat(*leaves):
            return closed(*jax.tree_util.tree_unflatten(tree, leaves))

        return _kept_call(function, lambda: _constants_key(constants, statics), tree, leaves, flat,
                          lambda: closed(*args))

    return jit(baked)


def _constants_key(constants: tuple, statics: dict) -> dict:
    """What a :func:`baked_program`'s trace depends on besides its arguments: the statics, the constants'
    structure and every leaf's type, weak type, dtype, shape and bytes (``_Unkeyable`` where a leaf has no
    faithful bytes: objects, or an array not all on this process)."""
    import jax
    import numpy as np

    leaves, tree = jax.tree_util.tree_flatten(constants)
    values = []
    for leaf in leaves:
        try:
            array = np.asarray(leaf)
        except Exception as error:  # (a typed key, an array spread over processes)
            raise _Unkeyable(repr(type(leaf))) from error
        if array.dtype.kind not in "biufc":
            raise _Unkeyable(f"{array.dtype} constant")
        weak = getattr(leaf, "weak_type", isinstance(leaf, (bool, int, float, complex)))
        values.append(f"{type(leaf).__qualname__}:{'w' if weak else ''}{_canonical(array)}")
    return {"statics": statics, "constants": _canonical_tree(tree), "values": values}


def _kept_call(function: Callable, statics: Callable[[], dict], tree: Any, leaves: list, flat: Callable,
               plain: Callable):
    """``flat(*leaves)`` (in a trace) from the program kept on disk for ``function`` with the static values
    ``statics()`` gives (asked only where a program can be kept), the argument structure ``tree`` and the leaves'
    shapes and dtypes: loaded, or exported there first; ``plain()`` where no program can be kept (the cache off,
    several devices, an unkeyable static, what ``jax.export`` cannot keep)."""
    import jax

    folder = _programs_folder()
    if folder is None:
        return plain()
    specs = [jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, weak_type=leaf.aval.weak_type) for leaf in leaves]
    try:
        key = _key(function, statics(), tree, specs)
    except _Unkeyable:
        return plain()
    path = folder / f"{key}.jaxexport"
    exported = _loaded(path)
    if exported is None:
        try:
            exported = _exported(flat, specs, path)
        except Exception:  # what jax.export cannot keep (a kernel without a stable ABI): traced as usual
            return plain()  # (and an error of the function's own is raised from here)
    return exported.call(*leaves)


def exportable(cls: type) -> type:
    """Register a NamedTuple that a :func:`persistent_jit` program returns, so that the program can be kept (a
    kept program records its output's structure by the types' registered names)."""
    import jax

    jax.export.register_namedtuple_serialization(cls, serialized_name=f"{cls.__module__}.{cls.__qualname__}")
    return cls


class _Unkeyable(Exception):
    """A static value with no faithful text (an object known only by its address): its program is not kept."""


def _programs_folder() -> Path | None:
    import jax

    cache = jax.config.jax_compilation_cache_dir
    if not cache or not _programs_kept.get() or jax.device_count() != 1:
        return None
    return Path(cache) / PROGRAMS_FOLDER


def _loaded(path: Path):
    import jax

    try:
        return jax.export.deserialize(bytearray(path.read_bytes()))
    except Exception:  # missing, or damaged: exported again (over it)
        return None


def _exported(flat: Callable, specs: list, path: Path):
    import jax

    with programs_kept(False):  # programs nested in this one are part of its export
        exported = jax.export.export(jax.jit(flat))(*specs)
    partial = path.with_name(f"{path.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp")  # (the umask's permissions)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial.write_bytes(exported.serialize())
        os.replace(partial, path)  # whole or not at all: another process may be reading
    except OSError:  # a read-only or full cache: the program is used, only not kept
        with contextlib.suppress(OSError):
            partial.unlink(missing_ok=True)
    return exported


def _key(function: Callable, statics: dict, tree: Any, specs: list) -> str:
    import jax

    parts = [_FORMAT, _source_digest(), _versions(), jax.default_backend(), str(jax.config.jax_enable_x64),
             f"{function.__module__}.{function.__qualname__}", _canonical(statics), _canonical_tree(tree),
             ";".join(f"{s.shape}{s.dtype}{'w' if s.weak_type else ''}" for s in specs)]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


@functools.cache
def _source_digest() -> str:
    """SHA-256 of the package's Python sources: any change to the code is a new program."""
    digest = hashlib.sha256()
    root = Path(__file__).parent
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


@functools.cache
def _versions() -> str:
    import jax
    import jaxlib
    import numpy

    return (f"python {platform.python_version()} jax {jax.__version__} jaxlib {jaxlib.__version__} "
            f"numpy {numpy.__version__}")


def _canonical_tree(tree: Any) -> str:
    """A pytree structure as text: node types and their static data (:func:`_canonical`), children in order."""
    import jax

    if jax.tree_util.treedef_is_leaf(tree):
        return "*"
    node_type, data = tree.node_data()
    children = ",".join(_canonical_tree(child) for child in tree.children())
    return f"{_canonical(node_type)}[{_canonical(data)}]({children})"


def _canonical(value: Any) -> str:
    """Text that determines ``value``: exact for numbers (``repr`` of a float round-trips), arrays by their
    bytes, dataclasses by their fields, types and functions by their qualified names."""
    import numpy as np

    if value is None or isinstance(value, (bool, int, float, complex, str, bytes)):
        return repr(value)
    if isinstance(value, np.generic):
        return f"{value.dtype}:{value.item()!r}"
    if isinstance(value, np.ndarray):
        return f"array:{value.dtype}:{value.shape}:{hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest()}"
    if isinstance(value, (tuple, list)):
        return f"{type(value).__name__}({','.join(_canonical(item) for item in value)})"
    if isinstance(value, dict):
        return "{" + ",".join(f"{_canonical(k)}:{_canonical(v)}" for k, v in sorted(value.items(), key=repr)) + "}"
    if isinstance(value, (frozenset, set)):
        return "set{" + ",".join(sorted(_canonical(item) for item in value)) + "}"
    if isinstance(value, (type, types.FunctionType, types.BuiltinFunctionType)):
        name = f"{value.__module__}.{value.__qualname__}"
        if "<" in name:  # a lambda or a local function: its name does not say what it computes
            raise _Unkeyable(name)
        if isinstance(value, types.FunctionType) and value.__module__.split(".")[0] not in _VERSIONED:
            raise _Unkeyable(name)  # another package's function may change under the same name
        return name
    if dataclasses.is_dataclass(value):
        fields = ",".join(f"{f.name}={_canonical(getattr(value, f.name))}" for f in dataclasses.fields(value))
        return f"{_canonical(type(value))}({fields})"
    if hasattr(value, "__array__"):
        return _canonical(np.asarray(value))
    text = repr(value)
    if " at 0x" in text:
        raise _Unkeyable(text)
    return f"{_canonical(type(value))}:{text}"
