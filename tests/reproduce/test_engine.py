"""The reproduce engine: hashes, cache, failures, serial = Ray = ``almpc experiment``, joining a cluster."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from almpc.reproduce.engine import CALL, Engine, SerialExecutor, Task, TaskFailed, task_hash

from .conftest import TINY

SRC = str(Path(__file__).resolve().parents[2] / "src")
TIMING = ("step_ms_median",)  # wall-clock columns: the only ones allowed to differ between runs


def _strip(per_seed):
    return [[{k: v for k, v in row.items() if k not in TIMING} for row in rows] for rows in per_seed]


def test_hash_covers_config_and_file_bytes(tmp_path):
    model = tmp_path / "m.npz"
    model.write_bytes(b"one")
    a = Task(CALL, {"function": "json:loads", "kwargs": {"s": "4"}}, (str(model),))
    assert task_hash(a) == task_hash(dataclasses.replace(a, label="other name"))
    assert task_hash(a) != task_hash(dataclasses.replace(a, config={"function": "json:loads",
                                                                    "kwargs": {"s": "5"}}))
    model.write_bytes(b"two")
    assert task_hash(a) != task_hash(Task(CALL, a.config, ()))
    before = task_hash(a)
    model.write_bytes(b"one")
    assert task_hash(a) != before


def test_code_digest_covers_every_source_file_and_only_those(tmp_path):
    """The digest changes with a source file's bytes, its name, a new source file; not with caches
    or compiled objects; the default root is the package that runs (engine.py is in it)."""
    from almpc.reproduce.engine import code_digest, package_root

    root = tmp_path / "pkg"
    (root / "sub").mkdir(parents=True)
    (root / "a.py").write_text("x = 1\n")
    (root / "sub" / "k.c").write_text("int f(void) { return 1; }\n")
    first = code_digest(root)
    (root / "__pycache__").mkdir()
    (root / "__pycache__" / "a.cpython.pyc").write_bytes(b"compiled")
    (root / "sub" / "k.so").write_bytes(b"object")
    assert code_digest(root) == first
    (root / "sub" / "k.c").write_text("int f(void) { return 2; }\n")
    assert code_digest(root) != first
    (root / "sub" / "k.c").write_text("int f(void) { return 1; }\n")
    assert code_digest(root) == first
    (root / "a.py").rename(root / "b.py")
    assert code_digest(root) != first
    assert (package_root() / "reproduce" / "engine.py").is_file()
    assert code_digest() == code_digest(package_root())


def test_a_code_change_recomputes_and_no_change_reuses_the_cache(tmp_path):
    """Two runs over the same code: the second reads the cache. After a change to one source file:
    every task is new (the result could depend on that file); changed back: cached again."""
    code = tmp_path / "code"
    code.mkdir()
    (code / "model.py").write_text("GAIN = 1.0\n")

    def run():
        engine = Engine(tmp_path / "out", SerialExecutor(), progress=False, code_root=code)
        assert engine.call("json:loads", {"s": "[1]"}) == [1]
        assert engine.call("json:loads", {"s": "[2]"}) == [2]
        return dict(engine.counts)

    assert run() == {"cached": 0, "new": 2, "failed": 0}
    assert run() == {"cached": 2, "new": 0, "failed": 0}
    (code / "model.py").write_text("GAIN = 1.5\n")
    assert run() == {"cached": 0, "new": 2, "failed": 0}
    (code / "model.py").write_text("GAIN = 1.0\n")
    assert run() == {"cached": 2, "new": 0, "failed": 0}


def test_redraw_reads_tasks_of_other_code_by_configuration_and_computes_nothing(tmp_path):
    """``--redraw``: after a code change the tasks are found by kind, configuration and files (the
    code digest that computed them counted per digest); a task not in the cache fails without
    running; a task whose file bytes changed since it was cached is not reused."""
    from almpc.reproduce.engine import code_digest

    code, data = tmp_path / "code", tmp_path / "data.txt"
    code.mkdir()
    (code / "model.py").write_text("GAIN = 1.0\n")
    data.write_text("one")
    first = Engine(tmp_path / "out", SerialExecutor(), progress=False, code_root=code)
    assert first.call("json:loads", {"s": "[1]"}) == [1]
    assert first.call("json:loads", {"s": "[3]"}, files=(data,)) == [3]
    old = code_digest(code)
    (code / "model.py").write_text("GAIN = 1.5\n")  # a fix elsewhere: every hash changes

    redraw = Engine(tmp_path / "out", SerialExecutor(), progress=False, code_root=code, redraw=True)
    assert redraw.call("json:loads", {"s": "[1]"}) == [1]
    assert redraw.call("json:loads", {"s": "[3]"}, files=(data,)) == [3]
    with pytest.raises(TaskFailed, match="not in the cache"):
        redraw.call("json:loads", {"s": "[2]"}, label="never ran")
    assert redraw.counts == {"cached": 2, "new": 0, "failed": 1}
    assert redraw.failures[0]["task"] == "never ran"
    assert redraw.redraw.code_digests == {old: 2}
    data.write_text("two")  # the file a cached task read changed: its result is not that task's
    again = Engine(tmp_path / "out", SerialExecutor(), progress=False, code_root=code, redraw=True)
    with pytest.raises(TaskFailed, match="not in the cache"):
        again.call("json:loads", {"s": "[3]"}, files=(data,))
    results = [p for p in (tmp_path / "out" / "cache").rglob("*.json") if not p.name.endswith(".task.json")]
    assert len(results) == 2  # nothing was computed or written by the redraws


def test_redraw_finds_a_task_whose_configuration_names_its_files_from_another_checkout(tmp_path):
    """A task whose arguments hold the paths of the files it reads (the real-flight sections pass
    the NanoBench CSVs) is found by a redraw from a checkout whose data lie elsewhere (same bytes)."""
    code = tmp_path / "code"
    code.mkdir()
    (code / "model.py").write_text("GAIN = 1.0\n")
    here, there, other = tmp_path / "a" / "f.csv", tmp_path / "b" / "f.csv", tmp_path / "b" / "g.csv"
    for path in (here, there, other):
        path.parent.mkdir(exist_ok=True)
        path.write_text("t,x\n0,1\n")
    first = Engine(tmp_path / "out", SerialExecutor(), progress=False, code_root=code)
    assert first.call("posixpath:basename", {"p": str(here)}, files=(here,)) == "f.csv"
    (code / "model.py").write_text("GAIN = 1.5\n")
    redraw = Engine(tmp_path / "out", SerialExecutor(), progress=False, code_root=code, redraw=True)
    assert redraw.call("posixpath:basename", {"p": str(there)}, files=(there,)) == "f.csv"
    with pytest.raises(TaskFailed, match="not in the cache"):  # another file (name) is another task
        redraw.call("posixpath:basename", {"p": str(other)}, files=(other,))
    assert redraw.counts == {"cached": 1, "new": 0, "failed": 1}


def test_a_task_asked_for_twice_at_once_runs_once_and_both_get_it_written(tmp_path, monkeypatch):
    """Two sections ask for the same task at once: it runs once, and the second request returns only
    once the result is on disk (it used to return when the result was computed, before the write:
    ENOENT in a full run)."""
    import threading
    import time

    engine = Engine(tmp_path, SerialExecutor(), progress=False)
    write, started = engine._write, threading.Event()

    def slow_write(*args, **kwargs):
        started.set()
        time.sleep(0.3)
        write(*args, **kwargs)

    monkeypatch.setattr(engine, "_write", slow_write)
    task = Task("call", {"function": "json:loads", "kwargs": {"s": "[7]"}}, (), "shared")
    first = threading.Thread(target=engine.result_path, args=(task,))
    first.start()
    assert started.wait(5)
    path = engine.result_path(task)  # asked while the first request writes
    assert path.is_file() and json.loads(path.read_text()) == [7]
    first.join()
    assert engine.counts == {"cached": 0, "new": 1, "failed": 0}


def test_a_failed_task_is_counted_not_cached_and_the_others_run(tmp_path):
    engine = Engine(tmp_path, SerialExecutor(), progress=False)
    with pytest.raises(TaskFailed, match="JSONDecodeError"):
        engine.call("json:loads", {"s": "{"}, label="bad")
    assert engine.call("json:loads", {"s": "[2.0]"}) == [2.0]
    assert engine.counts == {"cached": 0, "new": 1, "failed": 1}
    assert engine.failures[0]["task"] == "bad"
    results = [p for p in (tmp_path / "cache").rglob("*.json") if not p.name.endswith(".task.json")]
    assert len(results) == 1  # the failed task left nothing in the cache: a rerun tries it again
    assert engine.call("json:loads", {"s": "[2.0]"}) == [2.0]  # second time: from the cache
    assert engine.counts["cached"] == 1
    with pytest.raises(ValueError, match="--workers"):
        from almpc.reproduce.engine import make_executor

        make_executor(0, None)


def test_section_rows_equal_almpc_experiment(tiny_run, tmp_path):
    """The split into per-flight tasks changes no number: per-seed rows = run_experiment's."""
    from almpc.experiments.paper import ExperimentConfig, run_experiment

    _, done = tiny_run
    result = done["results"]["mixed_props"]
    assert done["counts"] == {"cached": 0, "new": 4, "failed": 0} and not result.failures
    import json

    run_experiment("mixed_props", ExperimentConfig(out=str(tmp_path), **TINY))
    expected = json.loads((tmp_path / "mixed_props.json").read_text())["per_seed"]
    assert _strip(json.loads(json.dumps(result.per_seed))) == _strip(expected)


def test_rerun_reads_the_cache_only(tiny_run):
    from almpc.reproduce import reproduce

    out, first = tiny_run
    again = reproduce(out, only=("mixed_props",), workers=1, settings=TINY, progress=False, command="tiny")
    assert again["counts"] == {"cached": 4, "new": 0, "failed": 0}
    assert again["results"]["mixed_props"].per_seed == first["results"]["mixed_props"].per_seed


def _ray_or_skip():
    try:
        import ray  # noqa: F401
    except ImportError as err:
        pytest.skip(f"ray is not installed: {err}")


def _arrays(path):
    from almpc.flight.record import _ARRAYS

    with np.load(path) as data:
        return {k: data[k] for k in _ARRAYS}


def test_ray_run_is_bit_identical_to_the_serial_run(tiny_run, tmp_path):
    _ray_or_skip()
    from almpc.reproduce import reproduce

    out, serial = tiny_run
    try:
        ray_run = reproduce(tmp_path, only=("mixed_props",), workers=2, settings=TINY, progress=False,
                            command="tiny")
    except Exception as err:  # noqa: BLE001 - Ray could not start on this machine
        pytest.skip(f"ray could not start here: {err!r}")
    assert ray_run["counts"] == {"cached": 0, "new": 4, "failed": 0}
    assert _strip(ray_run["results"]["mixed_props"].per_seed) == \
        _strip(serial["results"]["mixed_props"].per_seed)
    files = sorted(p.relative_to(out) for p in (out / "cache").rglob("*.npz"))
    assert files == sorted(p.relative_to(tmp_path) for p in (tmp_path / "cache").rglob("*.npz"))
    for rel in files:
        a, b = _arrays(out / rel), _arrays(tmp_path / rel)
        for k in a:
            assert np.array_equal(a[k], b[k], equal_nan=True), (rel, k)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_join_a_ray_head_started_on_the_loopback(tmp_path):
    """``ray start --head --block`` on 127.0.0.1 (stopped by its process id), then --address."""
    _ray_or_skip()
    ray_cli = Path(sys.executable).parent / "ray"
    port = _free_port()
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short (socket paths) and ours alone
    env = {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "RAY_USAGE_STATS_ENABLED": "0"}
    head = subprocess.Popen([str(ray_cli), "start", "--head", "--block", "--node-ip-address", "127.0.0.1",
                             "--port", str(port), "--num-cpus", "1", "--include-dashboard", "false",
                             "--disable-usage-stats", "--temp-dir", temp],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and head.poll() is None:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                time.sleep(1)
        if head.poll() is not None or time.monotonic() >= deadline:
            why = head.stdout.read()[-500:] if head.poll() is not None else "no answer in 90 s"
            pytest.skip(f"ray start --head did not come up here: {why}")
        from almpc.reproduce.engine import RayExecutor

        executor = RayExecutor(address=f"127.0.0.1:{port}")
        engine = Engine(tmp_path, executor, progress=False)
        try:
            assert "127.0.0.1" in executor.description and executor.workers == 1
            assert engine.call("json:loads", {"s": "[3]"}) == [3]
            assert engine.counts["new"] == 1
        finally:
            engine.close()
    finally:
        head.terminate()
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            head.kill()
            head.wait(timeout=30)
        shutil.rmtree(temp, ignore_errors=True)


def test_task_cpu_time_is_counted_per_section_and_read_back_from_the_cache(tmp_path):
    """A task's CPU time on its worker goes into its .task.json and the engine's per-section sum; a
    rerun reads the same numbers from the cache; sleeping is not CPU time."""
    import json

    def run():
        engine = Engine(tmp_path, SerialExecutor(), progress=False)
        engine.section = "a"
        engine.call("os:system", {"command": "sleep 1"}, label="sleep")
        engine.map_threads(lambda s: engine.call("json:loads", {"s": s}), ["[1]", "[2]"])
        engine.section = "b"
        engine.call("json:loads", {"s": "[3]"})
        return engine

    first = run()
    tasks = [json.loads(p.read_text()) for p in (tmp_path / "cache").rglob("*.task.json")]
    recorded = {t["config"]["kwargs"].get("s", t["label"]): t["cpu_s"] for t in tasks}
    assert set(recorded) == {"sleep", "[1]", "[2]", "[3]"}
    # 1 s of wall time, next to no CPU (a shell's start-up: 0.2 s was seen on a loaded machine)
    assert recorded["sleep"] < 0.5
    assert first.cpu_s["a"] == pytest.approx(recorded["sleep"] + recorded["[1]"] + recorded["[2]"], abs=1e-2)
    assert first.cpu_s["b"] == pytest.approx(recorded["[3]"], abs=1e-2)
    again = run()
    assert again.counts["cached"] == 4
    assert again.cpu_s == pytest.approx({k: round(v, 3) for k, v in first.cpu_s.items()}, abs=1e-2)
