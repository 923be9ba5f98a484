"""One execution engine for independent tasks: in this process, in a pool of local processes, or as
Ray tasks (a local Ray instance by default, or a running cluster given its address).

    for index, result in map_tasks(fn, items, engine="ray", workers=8, init=load_models, init_args=(cfg,)):
        ...

``fn(item)`` runs once per item; results come back as tasks finish (in any order) with the item's
index. ``init(*init_args)`` prepares a worker process (loads models, say) once: before the first task
a process runs with that initialiser, not before every task (a Ray worker process that runs tasks of
several maps keeps the last initialisation; the key is the initialiser's name and its pickled
arguments). Every task process uses ``threads`` torch / OpenMP threads (1 by default); the calling
process is left as it is.

Failures: ``on_error="raise"`` (default) stops submitting at the first failing task, waits for the
tasks already running and yields their results, then raises :class:`TaskError` naming the failing
item (its ``__cause__`` is the task's exception when it could be sent back, with the remote traceback).
``on_error="return"`` yields ``(index, TaskError)`` for each failing item and goes on. Callers are
expected to be resumable (skip finished outputs), so a failure never costs the finished tasks.
Stopping: when the caller stops early (Ctrl-C, an exception, a ``break`` out of the loop) the local
pool's running tasks are terminated (a resumable caller redoes them); when the caller is killed its
pool processes notice within a second and exit (they do not run on, orphaned, to the end).

Output: unless the root logger is at DEBUG (``intertrack --verbose``) or ``quiet=False``, a task's
prints and progress bars are dropped and its log records below WARNING are not kept; its warnings
and errors come back with its result and are logged here, prefixed with the item's label (so
parallel tasks do not draw over the caller's progress bar). Verbose: task processes log to the
console at the caller's level and Ray streams its workers' output.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import pickle
import sys
import traceback
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["ENGINES", "Engine", "TaskError", "check_engine", "map_tasks"]

log = logging.getLogger(__name__)

Engine = Literal["local", "ray"]
ENGINES: tuple[str, ...] = ("local", "ray")
RAY_MISSING = "--engine ray needs Ray, an optional dependency: pip install 'intertrack[ray]'"


class TaskError(RuntimeError):
    """A task failed: ``index`` and ``item`` of the task, ``label`` naming it, the exception's
    ``error_type`` and ``message``, and ``remote_traceback`` (text)."""

    def __init__(self, label: str, index: int, item: Any, error_type: str, message: str, remote_traceback: str = ""):
        super().__init__(f"{label}: {error_type}: {message}" if message else f"{label}: {error_type}")
        self.label, self.index, self.item = label, index, item
        self.error_type, self.message, self.remote_traceback = error_type, message, remote_traceback

    def __reduce__(self):
        return (TaskError, (self.label, self.index, self.item, self.error_type, self.message, self.remote_traceback))


class _RemoteTraceback(Exception):
    def __init__(self, tb: str):
        super().__init__(tb)
        self.tb = tb

    def __str__(self) -> str:
        return self.tb


@dataclass(frozen=True)
class _Failure:
    """A task's exception as it travels back: names and text always, the exception itself when it
    survives pickling."""

    error_type: str
    message: str
    traceback: str
    exception: BaseException | None = None


@dataclass(frozen=True)
class _Spec:
    """What every task of one map needs besides its item."""

    fn: Callable
    init: Callable | None
    init_args: tuple
    init_key: str
    threads: int | None  # None: leave the process's thread settings alone (in-process)
    quiet: bool
    log_level: int


# ----------------------------------------------------------------------------------- worker side

_INITIALISED: str | None = None  # the init key this process was last initialised with
_CONSOLE: logging.Handler | None = None  # the console handler a task process got from _worker_logging

Records = list[tuple[int, str, str]]  # (level, logger name, message) of a quiet task's WARNING+ records


def _set_threads(n: int | None) -> None:
    if n is None:
        return
    if "torch" in sys.modules:
        import torch

        if torch.get_num_threads() != n:
            torch.set_num_threads(n)
    else:  # read when torch (or numpy's BLAS) is first imported
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            os.environ[var] = str(n)


def _worker_logging(level: int, quiet: bool) -> None:
    """A task process's logging: a console handler at the caller's level for a verbose map (a
    spawned or Ray worker has none); a quiet one sends its records back instead."""
    global _CONSOLE
    root = logging.getLogger()
    for noisy in ("trimesh", "PIL", "matplotlib", "OpenGL", "anny"):
        logging.getLogger(noisy).setLevel(max(level, logging.WARNING))
    if quiet or _CONSOLE is not None:
        return
    root.setLevel(level)
    if not root.handlers:
        _CONSOLE = logging.StreamHandler(sys.__stderr__)
        _CONSOLE.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        root.addHandler(_CONSOLE)


class _Collect(logging.Handler):
    def __init__(self, records: Records):
        super().__init__(logging.WARNING)
        self.records = records
        self.setFormatter(logging.Formatter("%(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append((record.levelno, record.name, self.format(record)))


@contextlib.contextmanager
def _task_output(quiet: bool, records: Records | None) -> Iterator[None]:
    """While a quiet task runs: drop prints and progress bars, keep only WARNING+ records (in a
    task process collected into ``records``, which go back with the result)."""
    if not quiet:
        yield
        return
    root = logging.getLogger()
    old = root.level
    root.setLevel(max(old, logging.WARNING))
    collect = _Collect(records) if records is not None else None
    console = _CONSOLE if _CONSOLE in root.handlers else None
    if console is not None:
        root.removeHandler(console)
    if collect is not None:
        root.addHandler(collect)
    try:
        with open(os.devnull, "w") as null, contextlib.redirect_stdout(null), contextlib.redirect_stderr(null):
            yield
    finally:
        root.setLevel(old)
        if collect is not None:
            root.removeHandler(collect)
        if console is not None:
            root.addHandler(console)


def _qualname(f: Callable) -> str:
    return f"{getattr(f, '__module__', '?')}.{getattr(f, '__qualname__', repr(f))}"


def _failure(e: BaseException) -> _Failure:
    tb = traceback.format_exc()
    try:
        exc = pickle.loads(pickle.dumps(e))  # some exceptions pickle but do not unpickle
    except Exception:
        exc = None
    return _Failure(type(e).__name__, str(e), tb, exc)


def _execute(spec: _Spec, item: Any) -> tuple[str, Any, Records]:
    """Run one task in whatever process this is: ("ok", result, records) or ("err", _Failure,
    records); ``records``: a quiet task process's WARNING+ log records, for the caller to show."""
    global _INITIALISED
    phase = "task"
    task_process = spec.threads is not None
    records: Records = []
    try:
        _set_threads(spec.threads)
        if task_process:
            _worker_logging(spec.log_level, spec.quiet)
        with _task_output(spec.quiet, records if task_process else None):
            if spec.init is not None and _INITIALISED != spec.init_key:
                phase = f"worker initialiser {_qualname(spec.init)}"
                _INITIALISED = None
                spec.init(*spec.init_args)
                _INITIALISED = spec.init_key
                _set_threads(spec.threads)  # the initialiser may have imported torch
                phase = "task"
            return "ok", spec.fn(item), records
    except (Exception, SystemExit) as e:
        f = _failure(e)
        if phase != "task":
            f = _Failure(f.error_type, f"in the {phase}: {f.message}", f.traceback, f.exception)
        return "err", f, records


def _exit_with_parent(parent: int, period: float = 0.5) -> None:
    """A pool process's initialiser: a daemon thread ends this process when the process that
    started it is gone (killed, say: its workers would otherwise run their tasks to the end, and
    start the next ones, with nobody to collect them)."""
    import threading
    import time

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _ray_execute(spec: _Spec, item: Any) -> tuple[str, Any, Records]:
    return _execute(spec, item)


# ----------------------------------------------------------------------------------- caller side


def check_engine(engine: str) -> None:
    """Raise ``ValueError`` for an unknown engine and ``ImportError`` (naming the pip extra) when
    ``engine="ray"`` and Ray is not installed."""
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; choose one of {', '.join(ENGINES)}")
    if engine == "ray":
        _import_ray()


def _import_ray():
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage-stats prompt or upload
    try:
        import ray
    except ImportError as e:
        raise ImportError(RAY_MISSING) from e
    return ray


def _default_label(index: int, item: Any) -> str:
    r = repr(item)
    return f"item {index} ({r[:77] + '...' if len(r) > 80 else r})"


def _init_key(init: Callable | None, init_args: tuple) -> str:
    if init is None:
        return ""
    try:
        digest = hashlib.sha1(pickle.dumps(init_args)).hexdigest()
    except Exception:  # unpicklable arguments cannot reach another process anyway
        digest = uuid.uuid4().hex
    return f"{_qualname(init)}:{digest}"


class _InProcess:
    """Tasks run one by one in this process, each when waited for."""

    def __init__(self, spec: _Spec):
        self.spec = spec

    def submit(self, item: Any, name: str) -> Any:
        return _Handle(item)

    def wait(self, handles: list) -> list[tuple[Any, tuple[str, Any, Records]]]:
        h = handles[0]
        return [(h, _execute(self.spec, h.item))]

    def close(self, abort: bool, running: list) -> None:
        pass


class _Handle:
    def __init__(self, item: Any):
        self.item = item


class _Pool:
    """A pool of spawned processes (concurrent.futures: a dead worker breaks the pool instead of
    hanging it; the pool is then restarted for the tasks not yet run)."""

    def __init__(self, spec: _Spec, workers: int):
        self.spec, self.workers = spec, workers
        self.pool = self._new()

    def _new(self):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        return ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"), initializer=_exit_with_parent,
                                   initargs=(os.getpid(),))  # fmt: skip

    def submit(self, item: Any, name: str) -> Any:
        return self.pool.submit(_execute, self.spec, item)

    def wait(self, handles: list) -> list[tuple[Any, tuple[str, Any, Records]]]:
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        done, _ = wait(handles, return_when=FIRST_COMPLETED)
        out, broken = [], False
        for fut in done:
            try:
                out.append((fut, fut.result()))
            except BrokenProcessPool:
                broken = True
                out.append((fut, ("err", _Failure("WorkerDied", "a worker process died while this task ran (killed, out "
                                                  "of memory or a crash in native code; the pool was restarted)", ""), [])))  # fmt: skip
            except Exception as e:  # e.g. a result that cannot be pickled
                out.append((fut, ("err", _Failure(type(e).__name__, str(e), "".join(traceback.format_exception(e))), [])))
        if broken:
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = self._new()
        return out

    def close(self, abort: bool, running: list) -> None:
        # aborted (Ctrl-C, or the caller stopped reading): end the running tasks too; shutdown alone
        # lets them run to the end and makes this process wait for them at exit
        if abort and hasattr(self.pool, "terminate_workers"):  # Python >= 3.14
            self.pool.terminate_workers()
            return
        # before 3.14 the executor has no public way to its processes: its private map, if still there
        procs = list((getattr(self.pool, "_processes", None) or {}).values()) if abort else []
        self.pool.shutdown(wait=not abort, cancel_futures=True)
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.join(5)


class _Ray:
    """Ray tasks of one CPU each; Ray is started here (and stopped at the end) unless it already is."""

    def __init__(self, spec: _Spec, workers: int, address: str | None, desc: str):
        self.ray = ray = _import_ray()
        self.started = False
        if not ray.is_initialized():
            address = address or os.environ.get("RAY_ADDRESS") or None
            verbose = spec.log_level <= logging.DEBUG
            # quiet tasks send their warnings back with their results (streamed worker output can
            # lose its last lines at shutdown); a verbose map streams the workers' output
            kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": verbose or not spec.quiet,
                                  "logging_level": logging.INFO if verbose else logging.WARNING}  # fmt: skip
            if address is None:
                kw["num_cpus"] = workers if workers > 0 else None
            ray.init(address=address, **kw)
            self.started = True
        elif address:
            log.warning("Ray is already initialised in this process; --ray-address %s is not used", address)
        self.spec_ref = ray.put(spec)
        self.remote = ray.remote(num_cpus=1)(_ray_execute)
        self.desc = desc or "task"

    def window(self) -> int:
        return max(1, int(self.ray.cluster_resources().get("CPU", 1)))

    def submit(self, item: Any, name: str) -> Any:
        return self.remote.options(name=f"{self.desc}:{name}"[:200]).remote(self.spec_ref, item)

    def wait(self, handles: list) -> list[tuple[Any, tuple[str, Any, Records]]]:
        ready, _ = self.ray.wait(handles, num_returns=1)
        ready, _ = self.ray.wait(handles, num_returns=len(handles), timeout=0) if len(handles) > 1 else (ready, None)
        out = []
        for ref in ready:
            try:
                out.append((ref, self.ray.get(ref)))
            except Exception as e:  # the worker died, the task was cancelled, the function failed to import
                out.append((ref, ("err", _Failure(type(e).__name__, str(e).strip(), ""), [])))
        return out

    def close(self, abort: bool, running: list) -> None:
        for ref in running if abort else []:
            with contextlib.suppress(Exception):
                self.ray.cancel(ref, force=True)
        if self.started:
            self.ray.shutdown()


def map_tasks(
    fn: Callable[[Any], Any],
    items: Iterable[Any],
    *,
    engine: Engine = "local",
    workers: int | None = 1,
    address: str | None = None,
    init: Callable[..., Any] | None = None,
    init_args: tuple = (),
    desc: str = "",
    unit: str = "task",
    progress: bool = True,
    label: Callable[[Any], str] | None = None,
    on_error: Literal["raise", "return"] = "raise",
    threads: int = 1,
    quiet: bool | None = None,
) -> Iterator[tuple[int, Any]]:
    """Run ``fn(item)`` for every item; yield ``(index, result)`` as tasks finish (any order).

    Args:
        fn: a module-level (importable, picklable) function of one item.
        items: the tasks' inputs (picklable).
        engine: ``local``: with ``workers`` <= 1 in this process, else a pool of spawned processes;
            ``ray``: Ray tasks of one CPU each, on a local Ray instance started here with ``workers``
            CPUs (and shut down at the end), on the cluster at ``address``, or on the Ray this
            process has already initialised.
        workers: tasks running at once; ``None`` or 0: one per CPU (local: this machine's; ray: the
            CPUs Ray has when the map starts).
        address: a Ray cluster (``ray://host:10001``, ``host:6379`` or ``auto``; default: the
            ``RAY_ADDRESS`` environment variable, else a local Ray); only with ``engine="ray"``.
        init: called as ``init(*init_args)`` once in each process before its first task (in this
            process, once per call); for per-process state such as loaded models.
        desc, unit, progress: the progress bar (tqdm) over the tasks; ``desc`` also names tasks
            in errors and in Ray.
        label: names an item in errors and in Ray (default: its index and repr).
        on_error: ``raise``: after the first failure run nothing new, yield the results of the tasks
            still running, then raise :class:`TaskError`; ``return``: yield ``(index, TaskError)``.
        threads: torch / OpenMP threads of each task process (not of this process).
        quiet: drop tasks' prints and progress bars and their log records below WARNING (default:
            unless the root logger is at DEBUG).
    """
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; choose one of {', '.join(ENGINES)}")
    if on_error not in ("raise", "return"):
        raise ValueError(f"on_error must be 'raise' or 'return', got {on_error!r}")
    if address and engine != "ray":
        raise ValueError("a Ray address needs --engine ray")
    items = list(items)
    if engine == "ray":
        _import_ray()  # the clear error before anything starts
    return _run(fn, items, engine=engine, workers=workers, address=address, init=init, init_args=tuple(init_args),
                desc=desc, unit=unit, progress=progress, label=label, on_error=on_error, threads=threads,
                quiet=quiet)  # fmt: skip


def _run(fn, items, *, engine, workers, address, init, init_args, desc, unit, progress, label, on_error, threads,
         quiet) -> Iterator[tuple[int, Any]]:  # fmt: skip
    from tqdm import tqdm

    n_workers = (os.cpu_count() or 1) if engine == "local" and not workers else int(workers or 0)
    root_level = logging.getLogger().getEffectiveLevel()
    quiet = root_level > logging.DEBUG if quiet is None else quiet
    in_process = engine == "local" and n_workers <= 1
    spec = _Spec(fn, init, init_args, uuid.uuid4().hex if in_process else _init_key(init, init_args),
                 None if in_process else threads, quiet, root_level)  # fmt: skip
    name = (lambda i: label(items[i])) if label else (lambda i: _default_label(i, items[i]))
    what = desc or "task"
    if not items:
        return
    bar = tqdm(total=len(items), desc=desc or None, unit=unit, disable=not progress, dynamic_ncols=True)
    backend: Any = None
    running: dict[Any, int] = {}
    pending = deque(range(len(items)))
    failure: TaskError | None = None
    failed = 0
    aborted = True
    try:
        if in_process:
            backend, window = _InProcess(spec), 1
        elif engine == "local":
            backend, window = _Pool(spec, min(n_workers, len(items))), min(n_workers, len(items))
        else:
            backend = _Ray(spec, n_workers, address, desc)
            window = n_workers if n_workers > 0 else backend.window()
        while running or (pending and failure is None):
            while pending and failure is None and len(running) < window:
                i = pending.popleft()
                running[backend.submit(items[i], name(i))] = i
            results = [(running.pop(h), outcome) for h, outcome in backend.wait(list(running))]
            for i, (status, value, records) in results:
                bar.update()
                for level, logger, msg in records:  # a quiet task process's warnings and errors
                    logging.getLogger(logger).log(level, "[%s] %s", name(i), msg)
                if status == "ok":
                    yield i, value
                    continue
                err = TaskError(f"{what} {name(i)}", i, items[i], value.error_type, value.message, value.traceback)
                if value.exception is not None:
                    cause = value.exception
                    if value.traceback:
                        cause.__cause__ = _RemoteTraceback(value.traceback)
                    err.__cause__ = cause
                elif value.traceback:
                    err.__cause__ = _RemoteTraceback(value.traceback)
                failed += 1
                bar.set_postfix(failed=failed)
                if on_error == "return":
                    yield i, err
                elif failure is None:
                    failure = err
                    if running:
                        log.warning("%s failed; waiting for the %d task(s) still running", err.label, len(running))
                else:
                    log.error("%s", err)
        aborted = False
    finally:
        bar.close()
        if backend is not None:
            backend.close(aborted, list(running))
    if failure is not None:
        raise failure
