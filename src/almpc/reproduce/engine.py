"""Tasks, their content hash, the on-disk cache and the executors (serial or Ray).

A :class:`Task` is one flight (a :class:`~almpc.flight.FlightSetup` plus the model file it flies) or
one call (a function of this package's task registry with JSON-able arguments and the data/model files
it reads). Its hash is SHA-256 over the canonical JSON of ``(kind, config, almpc version)``, the
digest of almpc's source code (:func:`code_digest`, computed once per run) and the bytes of every
file it uses, so a changed model file, setting or line of code gives a new task. The result (a
flight's ``.npz``, a call's strict JSON) is written under ``DIR/cache/<hash[:2]>/<hash>.<ext>`` the
moment it comes back: an interrupted run resumes from there and a finished run is not flown again.

Every result is read back from the cache file, whether it was just computed or found there, so a
serial run (``workers=1``, in this process), a Ray run and a cached rerun see the same bytes.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import importlib
import json
import os
import tempfile
import threading
import time
import traceback
from pathlib import Path

from almpc.io import atomic_path

FLIGHT, CALL = "flight", "call"


class TaskFailed(RuntimeError):
    """A task raised; ``label`` names it and ``error`` is its traceback's last line."""

    def __init__(self, label: str, error: str):
        super().__init__(f"{label}: {error}")
        self.label, self.error = label, error


@dataclasses.dataclass(frozen=True)
class Task:
    """One unit of work.

    Attributes:
        kind: ``"flight"`` (config = ``FlightSetup.as_dict()``) or ``"call"`` (config =
            ``{"function": "module:name", "kwargs": {...}}``, the function returns a JSON-able value).
        config: the full configuration, JSON-able (tuples compare as lists).
        files: paths whose bytes enter the hash (model files, datasets).
        label: human-readable name (progress, failures).
    """

    kind: str
    config: dict
    files: tuple = ()
    label: str = ""

    def __post_init__(self):
        if self.kind not in (FLIGHT, CALL):
            raise ValueError(f"Task.kind: expected {FLIGHT!r} or {CALL!r}, got {self.kind!r}")

    @property
    def suffix(self) -> str:
        return ".npz" if self.kind == FLIGHT else ".json"


def canonical_json(value) -> str:
    from almpc.flight.record import json_safe

    return json.dumps(json_safe(value), sort_keys=True, separators=(",", ":"), allow_nan=False)


# Source files whose bytes make up the code digest (compiled objects and caches are derived from them).
CODE_SUFFIXES = (".py", ".c", ".h")


def package_root() -> Path:
    """The directory of the almpc package that runs (a source checkout or an installed copy)."""
    import almpc

    return Path(almpc.__file__).resolve().parent


def code_digest(root: str | Path | None = None) -> str:
    """SHA-256 hex over the relative path and bytes of every source file (:data:`CODE_SUFFIXES`)
    under ``root`` (default: :func:`package_root`), in sorted order; ``__pycache__`` left out.
    About 130 files, a few milliseconds: the engine computes it once when it starts."""
    root = Path(root) if root is not None else package_root()
    h = hashlib.sha256()
    files = sorted(p for p in root.rglob("*") if p.suffix in CODE_SUFFIXES and p.is_file()
                   and "__pycache__" not in p.parts)
    for path in files:
        data = path.read_bytes()
        h.update(f"{path.relative_to(root).as_posix()}\0{len(data)}\0".encode())
        h.update(data)
    return h.hexdigest()


def task_hash(task: Task, code: str = "") -> str:
    """SHA-256 hex of the task's kind, config, almpc version, the code digest ``code``
    (:func:`code_digest`; the engine passes its own) and the bytes of its files."""
    from almpc import __version__

    h = hashlib.sha256(canonical_json({"kind": task.kind, "config": task.config,
                                       "almpc": __version__, "code": code}).encode())
    for path in sorted(str(p) for p in task.files):
        h.update(hashlib.sha256(Path(path).read_bytes()).digest())
    return h.hexdigest()


def flight_task(setup) -> Task:
    """The task of one :class:`~almpc.flight.FlightSetup` (the model file: ``model_path`` or the
    vehicle's shipped one, for every controller: the hash does not need to know which use it)."""
    from almpc.models import shipped_model_path

    model = Path(setup.model_path) if setup.model_path else shipped_model_path(setup.vehicle, "discrete")
    return Task(FLIGHT, setup.as_dict(), (str(model),) if model.is_file() else (), setup.label)


# --- what runs on a worker (top-level functions: picklable by reference) -------------------------------
def run_flight_bytes(config: dict) -> bytes:
    """Fly ``FlightSetup(**config)`` on this worker (one BLAS thread) -> the record's ``.npz`` bytes."""
    from threadpoolctl import threadpool_limits

    from almpc.flight import FlightSetup, fly
    from almpc.flight.setup import CrashLimits

    setup = FlightSetup(**{**config, "limits": CrashLimits(**config["limits"])})
    with threadpool_limits(1):
        record = fly(setup)
    with tempfile.TemporaryDirectory() as tmp:
        return record.to_npz(Path(tmp) / "r.npz").read_bytes()


def run_call_bytes(config: dict) -> bytes:
    """Call ``config["function"]`` (``module:name``) with ``config["kwargs"]`` -> strict JSON bytes."""
    from threadpoolctl import threadpool_limits

    from almpc.flight.record import dumps_strict

    module, name = config["function"].split(":")
    with threadpool_limits(1):
        value = getattr(importlib.import_module(module), name)(**config["kwargs"])
    return dumps_strict(value).encode()


def _flight_timed(config: dict) -> tuple[bytes, float]:
    """``(run_flight_bytes(config), CPU seconds of this process meanwhile)``."""
    start = time.process_time()
    return run_flight_bytes(config), time.process_time() - start


def _call_timed(config: dict) -> tuple[bytes, float]:
    start = time.process_time()
    return run_call_bytes(config), time.process_time() - start


# What an executor runs: the result's bytes and the task's CPU time [s] on its worker (the report's
# cost accounting: the sum over a run's tasks / cores is the wall time of an idle machine)
_RUNNERS = {FLIGHT: _flight_timed, CALL: _call_timed}


# --- executors -----------------------------------------------------------------------------------------
class SerialExecutor:
    """Runs each task at once in the calling thread (``--workers 1``)."""

    workers = 1
    description = "serial (this process)"

    def submit(self, kind: str, config: dict) -> concurrent.futures.Future:
        future: concurrent.futures.Future = concurrent.futures.Future()
        try:
            future.set_result(_RUNNERS[kind](config))
        except Exception as err:  # noqa: BLE001 - reported as this task's failure
            future.set_exception(err)
        return future

    def shutdown(self) -> None:
        pass


class RayExecutor:
    """Tasks as Ray remote functions (one CPU each). ``address``: join a running cluster
    (``ray start --head`` elsewhere); None: start Ray on this machine with ``workers`` CPUs
    (None: every core). The workers import almpc from the environment Ray was started in."""

    def __init__(self, workers: int | None = None, address: str | None = None):
        import ray

        self._ray = ray
        # the workers import almpc as this process does (a source checkout on PYTHONPATH included)
        path = os.environ.get("PYTHONPATH")
        env = {"env_vars": {"PYTHONPATH": path}} if address is None and path else None
        kwargs = dict(include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
        if address is not None:
            ray.init(address=address, **kwargs)
        else:
            # "local": always a fresh instance (never a cluster another run left in /tmp/ray)
            ray.init(address="local", num_cpus=workers or os.cpu_count(), runtime_env=env, **kwargs)
        self.workers = int(ray.cluster_resources().get("CPU", 1))
        where = f" at {address}" if address else ""
        self.description = f"Ray {ray.__version__}, {self.workers} CPUs{where}"
        self._remote = {k: ray.remote(num_cpus=1, max_retries=0)(f) for k, f in _RUNNERS.items()}

    def submit(self, kind: str, config: dict) -> concurrent.futures.Future:
        return self._remote[kind].remote(config).future()

    def shutdown(self) -> None:
        self._ray.shutdown()


_LOCAL = SerialExecutor()


def make_executor(workers: int | None, address: str | None):
    """``workers == 1`` (and no address): serial; otherwise Ray."""
    if workers is not None and workers < 1:
        raise ValueError(f"--workers: expected an integer >= 1, got {workers}")
    if workers == 1 and address is None:
        return SerialExecutor()
    return RayExecutor(workers, address)


# --- the engine ----------------------------------------------------------------------------------------
class Engine:
    """Runs tasks through the cache and an executor; counts cached / new / failed tasks.

    ``result_path(task)`` blocks until the task's result is in the cache and returns its path (thread
    safe: a task asked for twice at once runs once). A failure raises :class:`TaskFailed` and is kept
    in ``failures`` (nothing of it is cached, so a rerun tries it again).
    """

    def __init__(self, out: str | Path, executor, progress: bool = True, code_root: str | Path | None = None,
                 redraw: bool = False):
        self.cache = Path(out) / "cache"
        self.code = code_digest(code_root)  # once per run: a code change gives new tasks
        # redraw: compute nothing; every task is read from the cache by its configuration and files
        # alone, whatever code computed it (:class:`RedrawIndex`); a task not there fails
        self.redraw = RedrawIndex(self.cache) if redraw else None
        self.executor = executor
        self.counts = {"cached": 0, "new": 0, "failed": 0}
        # CPU seconds of the tasks on their workers, per section (new tasks: measured now; cached
        # ones: as measured when they ran, read from their .task.json)
        self.cpu_s: dict[str, float] = {}
        self._section = threading.local()
        self.failures: list[dict] = []
        self._lock = threading.Lock()
        self._written: dict[Path, threading.Event] = {}  # tasks running: set once written
        self._stopped = False
        self._bar = _progress_bar() if progress else None
        self.started = time.time()

    def path_of(self, task: Task) -> Path:
        if self.redraw is not None:
            found = self.redraw.find(task)
            if found is not None:
                return found
        h = task_hash(task, self.code)
        return self.cache / h[:2] / f"{h}{task.suffix}"

    def result_path(self, task: Task, local: bool = False) -> Path:
        if self._stopped:
            raise TaskFailed(task.label, "the run was stopped")
        path = self.path_of(task)
        with self._lock:
            if path.is_file() and path not in self._written:
                self.counts["cached"] += 1
                self._add_cpu(_recorded_cpu(path))
                self._tick(new=1, done=1)
                return path
            if self.redraw is not None:
                self.counts["failed"] += 1
                message = "not in the cache (--redraw computes nothing)"
                self.failures.append({"task": task.label, "hash": path.stem, "error": message})
                raise TaskFailed(task.label, message)
            written = self._written.get(path)
            owner = written is None  # the first request runs it; the others wait until it is written
            if owner:
                written = self._written[path] = threading.Event()
                self._tick(new=1)
        if not owner:
            return self._wait_written(path, written, task)
        try:
            return self._run(path, task, local)
        finally:
            with self._lock:
                self._written.pop(path, None)
            written.set()

    def _run(self, path: Path, task: Task, local: bool) -> Path:
        """Run ``task`` (this thread owns it), write its result to ``path``; failures counted."""
        executor = _LOCAL if local else self.executor  # the serial executor runs the task right here
        future = executor.submit(task.kind, task.config)
        try:
            data, cpu = self._wait(future, task)
        except Exception as err:  # noqa: BLE001 - one task's failure must not stop the others
            message = _last_line(err)
            with self._lock:
                if not self._stopped:  # a task cut off by Ctrl-C is not a failure
                    self.counts["failed"] += 1
                    self.failures.append({"task": task.label, "hash": path.stem, "error": message})
                    self._tick(done=1)
            raise TaskFailed(task.label, message) from err
        self._write(path, task, data, cpu)
        with self._lock:
            self._add_cpu(cpu)
            self.counts["new"] += 1
            self._tick(done=1)
        return path

    def _wait_written(self, path: Path, written: threading.Event, task: Task) -> Path:
        """A task another thread runs: its path once the result is written (not merely computed: a
        request that returned on the result alone read a file not yet there, ENOENT, in a full run)."""
        while not written.wait(timeout=1.0):
            if self._stopped:
                raise TaskFailed(task.label, "the run was stopped")
        if not path.is_file():
            raise TaskFailed(task.label, "failed (counted once, by the request that ran it)")
        return path

    def _wait(self, future: concurrent.futures.Future, task: Task) -> tuple[bytes, float]:
        """The future's (bytes, CPU seconds); gives up within a second of :meth:`stop` (Ctrl-C)."""
        while True:
            try:
                return future.result(timeout=1.0)
            except concurrent.futures.TimeoutError:
                if self._stopped:
                    raise TaskFailed(task.label, "the run was stopped") from None

    def flight(self, setup):
        """The :class:`~almpc.flight.FlightRecord` of ``setup`` (from the cache or flown)."""
        from almpc.flight import read_npz

        return read_npz(self.result_path(flight_task(setup)))

    def call(self, function: str, kwargs: dict, files: tuple = (), label: str = "", local: bool = False):
        """The JSON value of ``function(**kwargs)`` (from the cache or computed). ``local``: run it in
        the calling thread of this process (a call that reads this machine's files, e.g. the cache)."""
        task = Task(CALL, {"function": function, "kwargs": kwargs}, tuple(str(f) for f in files),
                    label or function)
        return json.loads(self.result_path(task, local=local).read_text())

    def stop(self) -> None:
        self._stopped = True

    # --- cost accounting per section -------------------------------------------------------------------
    @property
    def section(self) -> str:
        """The section the calling thread works for (set by the section's driver thread)."""
        return getattr(self._section, "name", "")

    @section.setter
    def section(self, name: str) -> None:
        self._section.name = name

    def map_threads(self, fn, items) -> list:
        """``[fn(item) for item in items]``, each in its own thread (so their tasks run at once),
        the calling thread's section carried over; with the serial executor one after the other."""
        name = self.section

        def run(item):
            self.section = name
            return fn(item)

        items = list(items)
        if isinstance(self.executor, SerialExecutor):
            # the tasks run in this process: one at a time, in order (concurrent trainings would share
            # torch's global seed and thread settings, so serial runs would not repeat bit for bit)
            return [run(item) for item in items]
        with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, len(items))) as pool:
            return list(pool.map(run, items))

    def add_cpu(self, cpu: float) -> None:
        """Count ``cpu`` seconds a task reports beyond its own process (subprocesses it ran, which
        ``time.process_time()`` does not see) for the calling thread's section."""
        with self._lock:
            self._add_cpu(cpu)

    def _add_cpu(self, cpu: float) -> None:
        name = self.section
        self.cpu_s[name] = self.cpu_s.get(name, 0.0) + float(cpu)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        self.executor.shutdown()

    def _write(self, path: Path, task: Task, data: bytes, cpu: float = 0.0) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path.with_suffix(".task.json")) as tmp:
            Path(tmp).write_text(canonical_json({"kind": task.kind, "label": task.label,
                                                 "config": task.config, "files": list(task.files),
                                                 "file_sha256": _file_digests(task.files),
                                                 "code": self.code, "cpu_s": round(cpu, 3)}))
        with atomic_path(path) as tmp:
            Path(tmp).write_bytes(data)

    def _tick(self, new: int = 0, done: int = 0) -> None:
        if self._bar is None:
            return
        if new:
            self._bar.total += new
        if done:
            self._bar.update(done)
        self._bar.set_postfix(self.counts, refresh=True)


def _file_digests(files) -> list[str]:
    """SHA-256 hex of each file's bytes, in the order given."""
    return [hashlib.sha256(Path(f).read_bytes()).hexdigest() for f in files]


def _config_key(kind: str, config, files) -> str:
    """What identifies a task apart from the code and its files' bytes: its kind, configuration and
    file names (names, not paths: the hash holds the bytes, so a checkout elsewhere reads the same
    cache). The task's file paths inside its configuration (a section passing the flights it reads
    as arguments) count by name too."""
    names = {str(f): Path(f).name for f in files}
    return canonical_json({"kind": kind, "config": _paths_as_names(config, names),
                           "files": sorted(names.values())})


def _paths_as_names(value, names: dict[str, str]):
    """``value`` (JSON-like) with every string that is a key of ``names`` replaced by its value."""
    if isinstance(value, str):
        return names.get(value, value)
    if isinstance(value, dict):
        return {k: _paths_as_names(v, names) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_paths_as_names(v, names) for v in value]
    return value


class RedrawIndex:
    """The tasks of a cache by configuration, for ``almpc reproduce --redraw``: redraw a report (after
    a fix of the report's own code, say) from finished tasks, computing nothing.

    A task is found when a ``.task.json`` of the cache has its kind, configuration and file names and,
    where it recorded them (caches written since), the same file bytes; several matches: the newest.
    ``code_digests`` counts the code digests of the tasks read ("not recorded" for older caches): the
    report names them, since the code that computed a redrawn task is not the code that draws it."""

    def __init__(self, cache: Path):
        self._by_key: dict[str, list[tuple[float, Path, dict]]] = {}
        self.code_digests: dict[str, int] = {}
        self._lock = threading.Lock()
        for meta in sorted(Path(cache).glob("*/*.task.json")):
            try:
                info = json.loads(meta.read_text())
                key = _config_key(info["kind"], info["config"], info.get("files", ()))
            except (OSError, ValueError, KeyError):
                continue  # a damaged entry is not a task (a recompute would rewrite it)
            result = meta.with_name(meta.name.removesuffix(".task.json")
                                    + (".npz" if info["kind"] == FLIGHT else ".json"))
            if result.is_file():
                self._by_key.setdefault(key, []).append((result.stat().st_mtime, result, info))

    def find(self, task: Task) -> Path | None:
        """The cached result of ``task`` (newest match), or None."""
        matches = sorted(self._by_key.get(_config_key(task.kind, task.config, task.files), ()),
                         key=lambda m: m[0], reverse=True)
        for _, path, info in matches:
            recorded = info.get("file_sha256")
            if recorded is not None and recorded != _file_digests(task.files):
                continue
            with self._lock:
                digest = info.get("code", "not recorded")
                self.code_digests[digest] = self.code_digests.get(digest, 0) + 1
            return path
        return None


def _recorded_cpu(path: Path) -> float:
    """The CPU seconds a cached task took when it ran (0 for a cache written before they were kept)."""
    try:
        return float(json.loads(path.with_suffix(".task.json").read_text()).get("cpu_s", 0.0))
    except (OSError, ValueError):
        return 0.0


def _progress_bar():
    from tqdm import tqdm

    # The total grows as the sections ask for their flights, so the ETA firms up as the run goes.
    return tqdm(total=0, unit="task", desc="reproduce", dynamic_ncols=True)


def _last_line(err: BaseException) -> str:
    text = "".join(traceback.format_exception_only(type(err), err)).strip().splitlines()
    return text[-1] if text else repr(err)
