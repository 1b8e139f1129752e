"""The process's resident memory: what a compilation leaves behind, and its peak.

XLA frees its compiler's working memory when a compilation ends, but glibc's allocator keeps
the freed pages of its per-thread arenas mapped, so a process that has compiled a large
program stays about a gigabyte above what it uses (``benchmarks/NOTES.md``). The train
step's buffers are fresh mappings on top of that, so the peak is the sum.
``release_freed_memory`` hands those free pages back (``malloc_trim``); call it after a large
compilation and before the program first runs. Elsewhere than glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc
import os
import resource
import sys


@functools.cache
def _malloc_trim():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):  # not glibc (e.g. musl)
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


def release_freed_memory() -> bool:
    """Returns memory that is free in the allocator's heaps to the OS; True if it could."""
    gc.collect()
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True


def drop_program_caches() -> None:
    """Drops JAX's caches of compiled programs (programs still referenced stay loaded) and
    returns the freed memory. What a process holds when a large compilation starts is the
    floor its compile peak stands on: call this before the train step's compilation (the
    initialiser's and eager operations' code, about 100 MB, ``benchmarks/NOTES.md``, attempt
    12) and after the initialiser has run (its program and garbage, attempt 15). A program
    dropped from a cache is compiled again if it is called again."""
    import jax  # noqa: PLC0415 (the module's other functions work without JAX)

    jax.clear_caches()
    release_freed_memory()


def compile_options() -> dict[str, bool]:
    """Compiler options for the model's programs (train, eval and predict steps): on the CPU,
    XLA's classic loop emitters. The fusion emitters, XLA's CPU default, need about a
    gigabyte more working memory to compile the 3-layer train step (1.55 against 0.54 GB,
    ``benchmarks/NOTES.md``, attempt 20), which was the process's peak; the classic ones
    ran the 3-layer step as fast and the 6-layer step 13 % slower. An
    ``xla_cpu_use_fusion_emitters`` setting in ``XLA_FLAGS`` takes precedence."""
    import jax  # noqa: PLC0415 (the module's other functions work without JAX)

    if jax.default_backend() != "cpu" or "xla_cpu_use_fusion_emitters" in os.environ.get(
        "XLA_FLAGS", ""
    ):
        return {}
    return {"xla_cpu_use_fusion_emitters": False}


def current_rss_mb() -> float:
    """Resident memory now (Linux: ``/proc/self/statm``; elsewhere the peak)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
    except OSError:
        return peak_rss_mb()
    return pages * resource.getpagesize() / 2**20


def peak_rss_mb() -> float:
    """The process's peak resident memory so far."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024  # bytes vs KiB
