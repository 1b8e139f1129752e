"""Fault injection on configs/tiny.py: a run that is stopped by SIGTERM, killed by SIGKILL while
it writes a checkpoint and at a random moment, resumed from a damaged checkpoint and a torn
log, and raced by a second run on its workdir ends with exactly the parameters and log rows of
an uninterrupted run.
Damaged caches and workdir locks are checked in-process.

The runs go through ``train.py`` in subprocesses sharing one persistent XLA compilation
cache and the uninterrupted tiny run with ``test_experiment.py`` (``conftest.py``), so they
compile nothing.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from configs import tiny
from hdgt_jax import run_config, train_loop
from hdgt_jax.data.cache import build as cache_build
from hdgt_jax.data.cache import store as cache_store
from hdgt_jax.logging_utils import read_metrics
from hdgt_jax.workdir_lock import LOCK_FILE, WorkdirInUseError, WorkdirLock
from tests.conftest import run_script

REPO = Path(__file__).resolve().parents[2]
STEPS = 8  # configs/tiny.py
# The flags of every run of the module: the tiny config, checkpointing every other step.
FLAGS = ("--config=configs/tiny.py", "--config.train.checkpoint_every=2")


@pytest.fixture(scope="module")
def env(subprocess_env) -> dict[str, str]:
    return subprocess_env


def _start(workdir: Path, env: dict[str, str], log: Path, *extra: str) -> subprocess.Popen:
    with open(log, "w") as out:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(
            [sys.executable, "train.py", f"--workdir={workdir}", *FLAGS, *extra],
            cwd=REPO,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            text=True,
        )


def _finish(proc: subprocess.Popen, log: Path, timeout: float = 600) -> tuple[int, str]:
    code = proc.wait(timeout=timeout)
    return code, log.read_text()


def _wait_for(condition, proc: subprocess.Popen, what: str, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if proc.poll() is not None:
            raise AssertionError(f"the run ended (status {proc.returncode}) before {what}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.002)


def _periodic(workdir: Path) -> Path:
    return workdir / "checkpoints" / "periodic"


def _steps(workdir: Path) -> list[int]:
    if not _periodic(workdir).exists():
        return []
    return sorted(int(p.name) for p in _periodic(workdir).iterdir() if p.name.isdigit())


def _params(workdir: Path, step: int):
    with ocp.StandardCheckpointer() as ckptr:
        return ckptr.restore(_periodic(workdir) / str(step) / "state")["flat_params"]


@pytest.fixture(scope="module")
def baseline(tiny_run) -> Path:
    """The session's uninterrupted tiny run (``conftest.py``): the same flags but the
    checkpoint interval, which changes no parameter."""
    return tiny_run[0]


def test_interrupted_damaged_and_raced_run_ends_like_an_uninterrupted_one(baseline, env, tmp_path):
    workdir = tmp_path / "run"
    names = ("first", "second", "killed", "anywhere", "last")
    logs = {name: tmp_path / f"{name}.log" for name in names}

    # 1. A run starts; a second run on the same workdir is refused at once, naming it.
    first = _start(workdir, env, logs["first"])
    lock = workdir / LOCK_FILE
    _wait_for(lambda: lock.exists() and lock.read_text().strip(), first, "the lock is taken")
    holder = json.loads(lock.read_text())
    assert holder["pid"] == first.pid
    second = _start(workdir, env, logs["second"])
    code, out = _finish(second, logs["second"])
    assert code == 1
    assert f"is in use by pid {first.pid} on host" in out and "Traceback" not in out, out

    # 2. SIGTERM (a preemption): the run checkpoints its current step and exits cleanly.
    first.send_signal(signal.SIGTERM)
    code, out = _finish(first, logs["first"])
    assert code == 0, out[-5000:]
    assert "stopped by SIGTERM after step" in out
    stopped_at = int(out.split("stopped by SIGTERM after step ")[1].split(":")[0])
    assert 1 <= stopped_at < STEPS and _steps(workdir)[-1] == stopped_at
    assert lock.read_text() == ""  # released

    # 3. A crash tore the last line of the log; the resumed run is killed while it writes a
    #    checkpoint (its second one, so that an older intact checkpoint exists).
    with open(workdir / "metrics.jsonl", "a") as f:
        f.write('{"step": 99, "train/lo')
    killed = _start(workdir, env, logs["killed"])
    seen: list[str] = []

    def mid_checkpoint() -> bool:
        if _periodic(workdir).exists():
            for p in _periodic(workdir).iterdir():
                if "tmp" in p.name and p.name not in seen:
                    seen.append(p.name)
        return len(seen) >= 2

    _wait_for(mid_checkpoint, killed, "a second checkpoint being written")
    killed.send_signal(signal.SIGKILL)
    code, out = _finish(killed, logs["killed"])
    assert code == -signal.SIGKILL
    assert "dropped its torn last line" in out, out[-3000:]

    # 4. Another resume is killed at a random moment (seeded: startup, a step, a save...).
    anywhere = _start(workdir, env, logs["anywhere"])
    time.sleep(random.Random(0).uniform(2.0, 12.0))
    anywhere.send_signal(signal.SIGKILL)
    anywhere.wait(timeout=60)

    # 5. The newest finished checkpoint is damaged on disk (truncated array files). The last
    #    resume also checkpoints by time (every step: the interval is a microsecond).
    steps = _steps(workdir)
    assert len(steps) >= 2, steps
    damaged = steps[-1]
    for path in (_periodic(workdir) / str(damaged) / "state").rglob("*"):
        if path.is_file() and path.parent.name == "d":
            path.write_bytes(path.read_bytes()[:8])
    last = _start(workdir, env, logs["last"], "--config.train.checkpoint_every_minutes=1e-8")
    code, out = _finish(last, logs["last"])
    assert code == 0, out[-5000:]
    assert f"periodic/{damaged} cannot be read" in out
    assert "resuming from the newest intact checkpoint" in out
    assert f"resumed from {workdir / 'checkpoints'} at step {steps[-2]}" in out
    assert any(
        p.name.startswith(f"periodic_{damaged}_")
        for p in (workdir / "checkpoints" / "damaged").iterdir()
    )

    assert _steps(workdir)[-3:] == [STEPS - 2, STEPS - 1, STEPS]  # time-based: every step

    # 6. The same parameters, bit for bit, and the same log rows as the uninterrupted run.
    for got, want in zip(
        jax.tree.leaves(_params(workdir, STEPS)),
        jax.tree.leaves(_params(baseline, STEPS)),
        strict=True,
    ):
        np.testing.assert_array_equal(got, want)
    rows = [r["step"] for r in read_metrics(str(workdir / "metrics.jsonl"))]
    want_rows = [r["step"] for r in read_metrics(str(baseline / "metrics.jsonl"))]
    assert rows == want_rows and len(rows) == len(set(rows))
    lines = (workdir / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == len(want_rows)  # the torn line and duplicates are gone from the file


def test_a_held_workdir_refuses_a_second_run_before_writing_anything(tmp_path):
    workdir = tmp_path / "run"
    workdir.mkdir()
    with WorkdirLock(str(workdir)):
        with pytest.raises(WorkdirInUseError, match=f"in use by pid {os.getpid()}"):
            train_loop.train_and_evaluate(tiny.get_config(), str(workdir))
    assert sorted(p.name for p in workdir.iterdir()) == [LOCK_FILE]


def test_a_stale_lock_of_a_dead_process_is_taken_over(tmp_path, capsys):
    (tmp_path / LOCK_FILE).write_text(json.dumps({"pid": 999999, "host": "elsewhere"}))
    with WorkdirLock(str(tmp_path)):
        assert json.loads((tmp_path / LOCK_FILE).read_text())["pid"] == os.getpid()
    assert "took over the lock of a run that is no longer running: pid 999999" in (
        capsys.readouterr().out
    )


@pytest.mark.parametrize("damage", ["truncate", "flip", "manifest"])
def test_a_damaged_cache_is_named_and_rebuilt(tmp_path, damage):
    config = tiny.get_config()
    config.data.num_val_scenes = 4
    config.data.shard_size = 2
    source = run_config.scene_source(config, "val")
    cfg = run_config.graph_config(config.data, source.num_history, source.num_future)
    first = cache_build.preprocess(
        source, cfg, str(tmp_path), split="val", shard_size=2, progress=False
    )
    written = dict(first.arrays)  # read now: the rebuild below replaces the same files
    shard = Path(first.directory) / "shard_00001.array_record"
    if damage == "truncate":
        shard.write_bytes(shard.read_bytes()[:-100])
    elif damage == "flip":
        data = bytearray(shard.read_bytes())
        data[200] ^= 0xFF  # inside the first scene record (the file ends in padding)
        shard.write_bytes(bytes(data))
    else:
        manifest = Path(first.directory) / cache_store.MANIFEST
        manifest.write_text(manifest.read_text()[:50])
    culprit = cache_store.MANIFEST if damage == "manifest" else "shard_00001.array_record"
    with pytest.raises(cache_store.DamagedCacheError, match=culprit):
        cache_store.load_cache(first.directory)
    if damage == "flip":
        # Opened without the SHA-256 pass, the damaged scene is still caught when read.
        unverified = cache_store.load_cache(first.directory, verify=False)
        unverified.scene(0)  # shard 0 is intact
        with pytest.raises(cache_store.DamagedCacheError, match=f"{culprit}: record"):
            unverified.batch(np.array([2, 3]))
    messages: list[str] = []
    again = cache_build.preprocess(
        source, cfg, str(tmp_path), split="val", shard_size=2, progress=False, log=messages.append
    )
    assert any(culprit in m and "rebuilding" in m for m in messages), messages
    assert again.directory == first.directory
    for key, value in written.items():
        np.testing.assert_array_equal(again.arrays[key], value, err_msg=key)


def test_config_errors_come_before_anything_is_written(tmp_path):
    config = tiny.get_config()
    config.optim.warmup_epochs = 5.0  # 15 steps of warm-up in an 8-step run
    workdir = tmp_path / "run"
    with pytest.raises(ValueError, match=r"optim.warmup_epochs=5.0 is 15 steps"):
        train_loop.train_and_evaluate(config, str(workdir))
    assert not workdir.exists()
    with pytest.raises(ValueError, match="--workdir is empty"):
        train_loop.train_and_evaluate(tiny.get_config(), "")


def test_expected_errors_are_one_line_without_a_traceback(tmp_path):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    args = (f"--workdir={tmp_path / 'run'}", "--config=configs/tiny.py")
    bad = run_script("train.py", *args, "--config.train.batch_size=0", env=env)
    assert bad.returncode == 1
    (line,) = bad.stderr.strip().splitlines()
    assert line.startswith("error: train.batch_size=0 must be a positive multiple"), bad.stderr
    verbose = run_script("train.py", *args, "--config.train.batch_size=0", "--verbosity=1", env=env)
    assert verbose.returncode != 0 and "Traceback" in verbose.stderr
    unknown = run_script("train.py", *args, "--config.train.no_such_field=1", env=env)
    assert unknown.returncode == 1
    (line,) = unknown.stderr.strip().splitlines()
    assert line.startswith("error: the config has no field 'no_such_field'"), unknown.stderr
    empty = run_script("train.py", "--workdir=", env=env)
    assert empty.returncode == 1 and "error: --workdir is empty" in empty.stderr
    assert not (tmp_path / "run").exists()
