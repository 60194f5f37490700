"""JAX's persistent compilation cache in a per-user folder: compile once per machine.

Nothing here runs at import: the library leaves a caller's JAX configuration alone unless
:func:`enable_compilation_cache` is called (the command line, the demo and the notebooks do).
"""

from __future__ import annotations

import os
import warnings

import jax
from jax.experimental.compilation_cache import compilation_cache as _jax_cache


def default_cache_dir() -> str:
    """The folder :func:`enable_compilation_cache` uses without a `path`.

    ``$JAXFIL_CACHE_DIR`` when set, else ``$XDG_CACHE_HOME/jaxfil/jax`` (``~/.cache/jaxfil/jax``
    when ``XDG_CACHE_HOME`` is unset).
    """
    moved = os.environ.get("JAXFIL_CACHE_DIR", "")
    if moved:
        return os.path.abspath(os.path.expanduser(moved))
    base = os.environ.get("XDG_CACHE_HOME", "") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxfil", "jax")


def cache_disabled() -> bool:
    """Whether ``JAXFIL_NO_CACHE`` turns the cache off (any value but empty, ``0``, ``false``)."""
    return os.environ.get("JAXFIL_NO_CACHE", "").strip().lower() not in ("", "0", "false", "no")


def enable_compilation_cache(path: str | os.PathLike | None = None, *,
                             min_compile_time: float = 0.0) -> str | None:
    """Store every compiled JAX program on disk and reuse it in later processes.

    A new process that runs the same programs (same shapes, same jax/jaxlib, same machine) loads
    them instead of compiling again. It takes effect for compilations after the call, also when
    the process has compiled before (JAX's cache state is reset so that it sees the folder).

    **Arguments:**
    - `path`: the cache folder (created); default :func:`default_cache_dir` (the per-user XDG
      cache folder, or ``$JAXFIL_CACHE_DIR``).
    - `min_compile_time`: programs that compiled faster than this (s) are not stored.

    **Returns:** the folder in use, or None when ``JAXFIL_NO_CACHE=1`` turns the cache off or the
    folder cannot be created (a warning says why; nothing else changes then).

    The cache is trusted code: do not point it at a folder others can write to.
    """
    if cache_disabled():
        return None
    if not min_compile_time >= 0:
        raise ValueError(f"min_compile_time must be >= 0 (s), got {min_compile_time}")
    folder = os.path.abspath(os.fspath(path)) if path is not None else default_cache_dir()
    try:
        os.makedirs(folder, mode=0o700, exist_ok=True)
    except OSError as err:
        warnings.warn(f"jaxfil: no compilation cache, cannot create {folder}: {err}",
                      stacklevel=2)
        return None
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time))
    # -1: no size threshold, and no filesystem-dependent override of it.
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    # JAX decides once per process, at the first compilation, whether a cache is in use.
    _jax_cache.reset_cache()
    return folder
