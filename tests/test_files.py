"""``hdgt_jax.files``: a failed write loses nothing, links are not written through, and the
writers of user-facing files use it (predict tables, evaluation results, exports,
submissions, the metrics log)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from hdgt_jax import files
from hdgt_jax.logging_utils import MetricWriter

# A child that writes 1 MiB over an existing file under ``ulimit -f`` of 64 KiB (SIGXFSZ
# ignored, so the write fails with EFBIG as on a full disk).
_FILE_TOO_LARGE = """
import resource, signal, sys
from hdgt_jax import files
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (65536, 65536))
try:
    with files.atomic_file(sys.argv[1]) as f:
        f.write("x" * 2**20)
except OSError as e:
    print(e)
    sys.exit(3)
"""


def test_a_write_that_fails_leaves_the_previous_file_and_no_temporary(tmp_path):
    path = tmp_path / "out.csv"
    path.write_text("old,content\n")
    done = subprocess.run(
        [sys.executable, "-c", _FILE_TOO_LARGE, str(path)], capture_output=True, text=True
    )
    assert done.returncode == 3, done.stderr
    assert str(path) in done.stdout and "File too large" in done.stdout  # names the path
    assert path.read_text() == "old,content\n"
    assert os.listdir(tmp_path) == ["out.csv"]


def test_an_error_of_the_writer_keeps_the_old_file_and_success_replaces_it(tmp_path):
    path = tmp_path / "result.json"
    path.write_text("{}")
    os.chmod(path, 0o640)
    with pytest.raises(RuntimeError), files.atomic_file(str(path)) as f:
        f.write('{"half": ')
        raise RuntimeError("the writer failed")
    assert path.read_text() == "{}" and os.listdir(tmp_path) == ["result.json"]
    with files.atomic_file(str(path)) as f:
        f.write('{"whole": 1}')
    assert path.read_text() == '{"whole": 1}'
    assert os.stat(path).st_mode & 0o777 == 0o640  # the old file's permissions stay
    new = tmp_path / "new.bin"
    with files.atomic_file(str(new), "wb") as f:
        f.write(b"\x00\x01")
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(new).st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600


def test_a_link_is_never_written_through(tmp_path):
    target = tmp_path / "precious.txt"
    target.write_text("the user's own file")
    link = tmp_path / "metrics.jsonl"
    link.symlink_to(target)
    with pytest.raises(ValueError, match=r"metrics.jsonl: the file is a symbolic link"):
        with files.atomic_file(str(link)) as f:
            f.write("rows")
    # The training loop's metrics log on resume: refused, the target untouched.
    with pytest.raises(ValueError, match=r"metrics.jsonl: the metrics log is a symbolic link"):
        MetricWriter(str(tmp_path), start_step=4)
    assert target.read_text() == "the user's own file"


def test_a_directory_is_replaced_as_a_whole_or_not_at_all(tmp_path):
    path = tmp_path / "export"
    with files.atomic_directory(str(path)) as tmp:
        for name in ("a", "b"):
            (tmp_path / tmp / name).write_text("v1")
    assert sorted(os.listdir(path)) == ["a", "b"]
    with pytest.raises(RuntimeError), files.atomic_directory(str(path)) as tmp:
        (tmp_path / tmp / "a").write_text("v2")
        raise RuntimeError("the second file failed")
    assert sorted(os.listdir(path)) == ["a", "b"]
    assert (path / "a").read_text() == "v1"
    with files.atomic_directory(str(path)) as tmp:
        (tmp_path / tmp / "c").write_text("v3")
    assert os.listdir(path) == ["c"]
    assert sorted(os.listdir(tmp_path)) == ["export"]  # no temporary or old copy left


def test_predict_tables_and_evaluation_results_are_written_whole(tmp_path, monkeypatch):
    from hdgt_jax.commands import predict

    columns = {"scene_id": np.array(["a", "b"], object), "x_1": np.array([1.0, 2.0])}
    for name in ("pred.csv", "pred.parquet"):
        path = tmp_path / name
        predict.write_table(str(path), columns, {"run": "r"})
        before = path.read_bytes()

        def broken(*args, **kwargs):
            raise OSError(28, "No space left on device")

        with monkeypatch.context() as m:
            m.setattr("pyarrow.csv.write_csv", broken)
            m.setattr("pyarrow.parquet.write_table", broken)
            with pytest.raises(OSError, match=f"cannot write {path}: No space left"):
                predict.write_table(str(path), columns, {"run": "r"})
        assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["pred.csv", "pred.parquet"]


def test_a_foreseeable_write_failure_is_named_before_the_work(tmp_path):
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("")
    with pytest.raises(ValueError, match=r"pred.csv: the --out table cannot be written: .*"
                       r"not_a_dir is not a directory"):  # fmt: skip
        files.check_writable(str(blocker / "sub" / "pred.csv"), "--out table")
    files.check_writable(str(tmp_path / "new" / "deeper" / "pred.csv"))  # created on write
    link = tmp_path / "out.parquet"
    link.symlink_to(blocker)
    with pytest.raises(ValueError, match="out.parquet: the --out table is a symbolic link"):
        files.check_writable(str(link), "--out table")


def test_a_damaged_run_config_names_the_file(tmp_path):
    from hdgt_jax import run_config

    (tmp_path / "config.json").write_text('{"seed": 0, "train": {"batch_size": ')
    with pytest.raises(ValueError, match=r"config.json: not a readable run config \(Expecting "
                       r"value at line 1 column 37\); the file is damaged"):  # fmt: skip
        run_config.load_run_config(str(tmp_path))
