"""Shared by the end-to-end modules: one persistent XLA compilation cache and one tiny
training run (``train.py --config=configs/tiny.py``) per test session.

Under ``pytest -n 2 --dist loadgroup`` every module is its own group (its module fixtures
are built once), except the modules that run the tiny config through the command line,
which share a group, and so one worker, the cache and the run.

The suite's time is mostly XLA compiling tiny models, so the tests (and the processes they
start) compile with XLA's classic loop emitters (``TEST_XLA_FLAGS``): 10-50 % less compile
time for the same programs (the flag changes how kernels are generated, not the HLO), and
slower kernels, which tiny models do not notice. The model's own programs use these
emitters on the CPU anyway (``host_memory.compile_options``); the flag extends them to every
other program. Set ``XLA_FLAGS`` yourself to run the suite with other flags, e.g.
``XLA_FLAGS=--xla_cpu_use_fusion_emitters=true python -m pytest`` for XLA's defaults. (Not
``--xla_backend_optimization_level=0``, which would halve the compile time again: with it,
XLA's fused kernels returned NaN gradients that op-by-op execution of the same program does
not, ``benchmarks/NOTES.md``.)
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TEST_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false"
# Before anything imports JAX (conftest.py is imported before the test modules).
os.environ.setdefault("XLA_FLAGS", TEST_XLA_FLAGS)
# Modules that train configs/tiny.py in subprocesses: one worker for all of them.
_GROUPS = {
    "test_experiment": "tiny_runs",
    "test_faults": "tiny_runs",
    "test_streaming": "tiny_runs",
}


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items):
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            module = item.module.__name__.rsplit(".", 1)[-1]
            item.add_marker(pytest.mark.xdist_group(_GROUPS.get(module, module)))


@pytest.fixture(scope="session")
def subprocess_env(tmp_path_factory) -> dict[str, str]:
    """Environment of command-line runs: CPU, one persistent compilation cache that keeps
    every program (however fast it compiled), so only the session's first run compiles."""
    return {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "JAX_COMPILATION_CACHE_DIR": str(tmp_path_factory.getbasetemp() / "xla_cache"),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
    }


def run_script(script: str, *args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, script, *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, subprocess_env) -> tuple[Path, subprocess.CompletedProcess]:
    """(workdir, train.py process) of one uninterrupted tiny run: 8 steps, checkpoints at 4
    and 8, evaluations every 2 steps."""
    workdir = tmp_path_factory.mktemp("tiny_run") / "tiny"
    train = run_script(
        "train.py", f"--workdir={workdir}", "--config=configs/tiny.py", env=subprocess_env
    )
    assert train.returncode == 0, train.stderr[-5000:]
    return workdir, train
