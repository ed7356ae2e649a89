"""The paper reproduced by one command (``almpc reproduce``): the experiments of
:mod:`almpc.experiments.paper` split into per-flight tasks, run on Ray (or serially), cached on disk
by content hash, and drawn into one report (docs/reproduce.md).

- :mod:`.engine`: tasks, hashes, the cache, the serial and Ray executors;
- :mod:`.sections`: which experiment each report section runs, quick and full settings;
- :mod:`.claims`: the paper's numbers (typed from the paper) and the verdicts;
- :mod:`.report`: figures, ``index.html`` and ``report.md``.
"""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path


def reproduce(out: str | Path, only: tuple | None = None, quick: bool = False, workers: int | None = None,
              address: str | None = None, seeds: int | None = None, seed: int = 0,
              model_path: str | None = None, progress: bool = True, command: str | None = None,
              settings: dict | None = None, redraw: bool = False) -> dict:
    """Run the sections ``only`` (None: every one) and write the report under ``out``.

    ``settings``: ExperimentConfig fields over the mode's for every section (tests: short flights).
    ``redraw``: compute nothing, read every task from the cache by its configuration whatever code
    computed it (:class:`~almpc.reproduce.engine.RedrawIndex`; a task not there fails); the report's
    environment names the code digests the tasks came from.
    Returns ``{"index", "report", "counts", "failures", "results"}``; one task's failure is reported
    (and leaves its seed of its section out) without stopping the others.
    """
    from almpc.reproduce.engine import Engine, make_executor
    from almpc.reproduce.report import environment, git_commit, write_report
    from almpc.reproduce.sections import SECTION_NAMES, run_sections, section_config, write_section

    names = tuple(only) if only else SECTION_NAMES
    configs = {n: section_config(n, Path(out), quick, seed=seed, model_path=model_path, seeds=seeds,
                                 settings=settings) for n in names}  # validates the names before any work
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start, commit = time.perf_counter(), git_commit()  # the code that runs, not HEAD at the end
    executor = make_executor(1, None) if redraw else make_executor(workers, address)
    engine = Engine(out, executor, progress=progress, redraw=redraw)
    try:
        results = run_sections(engine, configs, parallel=not (workers == 1 and address is None))
    finally:
        engine.close()
    for name, result in results.items():
        try:
            write_section(result, out)
        except Exception as err:  # noqa: BLE001 - one section's tables must not stop the report
            message = f"{type(err).__name__}: {err}"
            result.failures.append(f"writing its tables failed: {message}")
            engine.failures.append({"task": f"section {name}", "hash": "", "error": message})
    wall = time.perf_counter() - start
    env = environment(engine.executor.description, wall, dict(engine.counts), commit)
    env["code_digest"] = engine.code  # part of every task's hash (engine.code_digest)
    if engine.redraw is not None:  # the tasks' own code, not the code that drew them
        env["redrawn_from_code_digests"] = dict(engine.redraw.code_digests)
    # CPU seconds of every task on its worker, per section (cached tasks: as measured when they ran);
    # the total over the machine's cores is what the run costs on an otherwise idle machine
    env["task_cpu_s"] = {k or "other": round(v, 1) for k, v in sorted(engine.cpu_s.items())}
    env["task_cpu_s_total"] = round(sum(engine.cpu_s.values()), 1)
    command = command or "almpc reproduce " + shlex.join(sys.argv[2:])
    index, md = write_report(out, results, env, engine.failures, command)
    return {"index": index, "report": md, "counts": dict(engine.counts), "failures": engine.failures,
            "results": results}
