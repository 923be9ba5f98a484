"""The execution engine: in this process, a pool of 2 spawned processes, and Ray with 2 CPUs (one
Ray instance for the module): complete results, the initialiser once per process, errors naming
the failing item without losing the finished tasks, the missing-Ray error."""

import contextlib
import logging
import os
import sys
import time
from pathlib import Path

import pytest

from intertrack.engine import TaskError, check_engine, map_tasks

# The task functions live in this module: spawned processes import it (they get this process's
# sys.path), Ray workers through PYTHONPATH (the fixture below).

_STATE: dict = {}
_WAIT = 60.0  # seconds a task waits for the event it needs before the test fails (never reached when it works)


def _wait_for(cond, what: str) -> None:
    """Poll ``cond()`` until it holds; a task that waits longer than _WAIT fails the test."""
    t0 = time.time()
    while not cond():
        if time.time() - t0 > _WAIT:
            raise TimeoutError(f"waited {_WAIT:.0f} s for {what}")
        time.sleep(0.01)


def _init(log_path: str, tag: str, meet: int = 1) -> None:
    with open(log_path, "a") as f:
        f.write(f"{os.getpid()}\n")
    _STATE.update(tag=tag, log=log_path, meet=meet)


def _task(x: int) -> tuple[int, int, str | None]:
    # every task waits until `meet` processes have been initialised: with two workers both processes
    # are running a task at once before any result comes back (a barrier, not a sleep)
    log_path, meet = _STATE.get("log"), _STATE.get("meet", 1)
    _wait_for(lambda: len(Path(log_path).read_text().split()) >= meet, f"{meet} task processes")
    return x * x, os.getpid(), _STATE.get("tag")


def _events(folder: str, wait: bool) -> None:
    _STATE.update(events=Path(folder), wait=wait)


def _fail_on_3(x: int) -> int:
    if x == 3:
        raise ValueError(f"no threes please ({x})")
    if x == 2 and _STATE["wait"]:  # item 2 returns only once the caller has seen item 3 fail beside it
        _wait_for((_STATE["events"] / "seen").exists, "the caller to see item 3 fail")
    return x


class _SeenFailure(logging.Handler):
    """Touches ``folder/seen`` when the engine says it waits for the tasks still running after a failure."""

    def __init__(self, folder: Path):
        super().__init__(logging.WARNING)
        self.folder = folder

    def emit(self, record: logging.LogRecord) -> None:
        if "failed; waiting for the" in record.getMessage():
            (self.folder / "seen").touch()


@contextlib.contextmanager
def _seen_failure(folder: Path):
    handler = _SeenFailure(folder)
    logging.getLogger("intertrack.engine").addHandler(handler)
    try:
        yield
    finally:
        logging.getLogger("intertrack.engine").removeHandler(handler)


def _die_on_1(x: int) -> int:
    events = _STATE["events"]
    died = events / "1"
    if x == 1:
        died.write_text(str(os.getpid()))
        os._exit(3)  # a worker killed mid-task (out of memory, a crash in native code)
    if x == 0:
        # item 0 runs beside item 1 and comes back only once item 1's process is gone (its result wakes
        # Python's executor, which then sees the dead worker)
        _wait_for(lambda: died.is_file() and died.read_text() and not _alive(int(died.read_text())), "item 1 to die")
    else:
        # later items return only in the restarted pool: one handed to the broken pool is stopped with it
        _wait_for((events / "restarted").exists, "the pool to restart")
    return x


def _threads(_) -> int:
    import torch

    return torch.get_num_threads()


def _noisy(x: int) -> int:
    print(f"print from task {x}")
    logging.getLogger("intertrack.test").info("info from task %d", x)
    logging.getLogger("intertrack.test").warning("warning from task %d", x)
    return x


def _init_log(tmp_path: Path) -> list[int]:
    p = tmp_path / "init.txt"
    return [int(x) for x in p.read_text().split()] if p.is_file() else []


def _check_run(results: dict, init_pids: list[int], n: int, tag: str) -> set[int]:
    assert sorted(results) == list(range(n))
    assert all(results[i][0] == i * i for i in range(n))
    assert all(r[2] == tag for r in results.values())  # the initialiser ran in the task's process first
    task_pids = {r[1] for r in results.values()}
    assert len(init_pids) == len(set(init_pids)), "a process was initialised twice"
    assert task_pids <= set(init_pids)
    assert len(init_pids) < n  # once per process, not per task
    return task_pids


def test_local_in_process(tmp_path):
    log = str(tmp_path / "init.txt")
    out = dict(map_tasks(_task, range(6), init=_init, init_args=(log, "a"), progress=False))
    pids = _check_run(out, _init_log(tmp_path), 6, "a")
    assert pids == {os.getpid()} and _init_log(tmp_path) == [os.getpid()]


def test_local_pool_two_processes(tmp_path):
    log = str(tmp_path / "init.txt")
    out = dict(map_tasks(_task, range(8), workers=2, init=_init, init_args=(log, "b", 2), progress=False))
    pids = _check_run(out, _init_log(tmp_path), 8, "b")
    assert os.getpid() not in pids and len(pids) == 2 and len(_init_log(tmp_path)) == 2
    # one torch thread per task process
    assert {t for _, t in map_tasks(_threads, range(2), workers=2, progress=False)} == {1}


@pytest.mark.parametrize("workers", [1, 2])
def test_local_error_names_the_item_and_keeps_the_finished(workers, tmp_path):
    got = []
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    with _seen_failure(tmp_path / "a"), pytest.raises(TaskError, match=r"numbers 3: ValueError: no threes please \(3\)") as e:
        for _, r in map_tasks(_fail_on_3, range(8), workers=workers, desc="numbers", label=str, progress=False,
                              init=_events, init_args=(str(tmp_path / "a"), workers > 1)):  # fmt: skip
            got.append(r)
    assert e.value.index == 3 and e.value.item == 3 and e.value.error_type == "ValueError"
    assert isinstance(e.value.__cause__, ValueError) and "_fail_on_3" in e.value.remote_traceback
    # every task started before the failure (2 ran beside 3) finished and came back; nothing after it started
    assert sorted(got) == [0, 1, 2]
    # on_error="return": the failure is one result among the others
    res = dict(map_tasks(_fail_on_3, range(6), workers=workers, on_error="return", progress=False,
                         init=_events, init_args=(str(tmp_path / "b"), False)))  # fmt: skip
    assert sorted(res) == list(range(6)) and isinstance(res[3], TaskError)
    assert all(res[i] == i for i in range(6) if i != 3)


def test_a_dead_worker_fails_its_task_and_the_pool_goes_on(tmp_path, monkeypatch):
    import intertrack.engine as engine

    pools, submitted, folder = [], {}, [tmp_path / "a"]  # which pool (0: first, 1: restarted) got each item
    new, submit = engine._Pool._new, engine._Pool.submit

    def tracked_new(self):
        pools.append(1)
        if len(pools) % 2 == 0:  # each map below starts one pool and restarts it once
            (folder[0] / "restarted").touch()
        return new(self)

    monkeypatch.setattr(engine._Pool, "_new", tracked_new)
    monkeypatch.setattr(engine._Pool, "submit", lambda self, item, name: submitted.setdefault(item, len(pools) - 1)
                        is None or submit(self, item, name))  # fmt: skip
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    res = dict(map_tasks(_die_on_1, range(6), workers=2, on_error="return", progress=False,
                         init=_events, init_args=(str(tmp_path / "a"), True)))  # fmt: skip
    assert sorted(res) == list(range(6)) and len(pools) == 2
    assert isinstance(res[1], TaskError) and res[1].error_type == "WorkerDied" and "item 1" in str(res[1])
    # item 0 ran beside item 1 and item 2 may have been handed to the pool before it noticed the death:
    # each comes back or fails with it; the items after them ran in the restarted pool
    died = lambda r: isinstance(r, TaskError) and r.error_type == "WorkerDied"  # noqa: E731
    assert all(res[i] == i or died(res[i]) for i in (0, 2))
    assert set(i for i in range(6) if submitted[i] == 0) <= {0, 1, 2}
    assert [res[i] for i in range(3, 6)] == [3, 4, 5]
    folder[0] = tmp_path / "b"
    with pytest.raises(TaskError, match="WorkerDied"):
        list(map_tasks(_die_on_1, range(3), workers=2, progress=False, init=_events, init_args=(str(tmp_path / "b"), True)))


def test_initialiser_failure_is_a_task_error():
    with pytest.raises(TaskError, match=r"item 0 \(0\): FileNotFoundError: in the worker initialiser .*_init"):
        list(map_tasks(_task, range(2), init=_init, init_args=("/nonexistent/dir/init.txt", "x"), progress=False))


@pytest.mark.parametrize("workers", [1, 2])
def test_quiet_tasks(capfd, caplog, workers):
    with caplog.at_level(logging.INFO):
        assert [r for _, r in map_tasks(_noisy, [7], workers=workers, quiet=True, progress=False)] == [7]
        out, err = capfd.readouterr()
        assert "print from task 7" not in out + err and "info from task 7" not in out + err
        msgs = [r.getMessage() for r in caplog.records]  # a task process's warning comes back with the result
        assert any(m.endswith("warning from task 7") for m in msgs) and not any("info from" in m for m in msgs)
        if workers == 1:
            caplog.clear()
            list(map_tasks(_noisy, [8], quiet=False, progress=False))
            assert "print from task 8" in capfd.readouterr().out
            assert "info from task 8" in [r.getMessage() for r in caplog.records]


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown engine"):
        map_tasks(_task, [1], engine="slurm")
    with pytest.raises(ValueError, match="needs --engine ray"):
        map_tasks(_task, [1], address="auto")
    with pytest.raises(ValueError, match="unknown engine"):
        check_engine("dask")
    assert list(map_tasks(_task, [], progress=False)) == []


def test_missing_ray_says_how_to_install(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails as if it were not installed
    with pytest.raises(ImportError, match=r"pip install 'intertrack\[ray\]'"):
        map_tasks(_task, [1], engine="ray")
    with pytest.raises(ImportError, match=r"intertrack\[ray\]"):
        check_engine("ray")
    from intertrack.cli.main import main

    assert main(["track-dataset", str(tmp_path), "--out", str(tmp_path / "runs"), "--engine", "ray"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'intertrack[ray]'" in err
    assert main(["synth", "--out", str(tmp_path / "ds"), "--engine", "ray"]) == 2
    assert "intertrack[ray]" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()  # the error comes before anything is written


@pytest.fixture(scope="module")
def ray_2cpu():
    ray = pytest.importorskip("ray")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    here = str(Path(__file__).parent)
    path = os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p)
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING,
             runtime_env={"env_vars": {"PYTHONPATH": path}})  # fmt: skip
    yield ray
    ray.shutdown()


def test_ray_results_and_initialiser_once_per_worker(ray_2cpu, tmp_path):
    log = str(tmp_path / "init.txt")
    out = dict(map_tasks(_task, range(8), engine="ray", workers=2, init=_init, init_args=(log, "r", 2), progress=False))
    pids = _check_run(out, _init_log(tmp_path), 8, "r")
    assert os.getpid() not in pids and len(pids) == 2
    assert {t for _, t in map_tasks(_threads, range(2), engine="ray", workers=2, progress=False)} == {1}
    assert ray_2cpu.is_initialized()  # a Ray this process started is left running


def test_ray_error_names_the_item_and_keeps_the_finished(ray_2cpu, tmp_path):
    got = []
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    with _seen_failure(tmp_path / "a"), pytest.raises(TaskError, match=r"numbers 3: ValueError: no threes please") as e:
        for _, r in map_tasks(_fail_on_3, range(8), engine="ray", workers=2, desc="numbers", label=str,
                              progress=False, init=_events, init_args=(str(tmp_path / "a"), True)):  # fmt: skip
            got.append(r)
    assert e.value.index == 3 and isinstance(e.value.__cause__, ValueError)
    assert sorted(got) == [0, 1, 2]
    res = dict(map_tasks(_fail_on_3, range(6), engine="ray", workers=2, on_error="return", progress=False,
                         init=_events, init_args=(str(tmp_path / "b"), False)))  # fmt: skip
    assert sorted(res) == list(range(6)) and isinstance(res[3], TaskError) and res[5] == 5


def test_ray_quiet_tasks_send_their_warnings_back(ray_2cpu, caplog):
    with caplog.at_level(logging.INFO):
        assert sorted(r for _, r in map_tasks(_noisy, [1, 2], engine="ray", workers=2, quiet=True, progress=False)) == [1, 2]
    msgs = sorted(r.getMessage() for r in caplog.records if r.name == "intertrack.test")
    assert msgs == ["[item 0 (1)] warning from task 1", "[item 1 (2)] warning from task 2"]


def test_a_task_whose_worker_died_is_reported_as_a_bug(tmp_path, monkeypatch, capsys):
    """A worker that died is not the user's error: the command shows the task's error with its
    traceback and asks for a report (exit code 1); a failed task caused by a user error is one line
    (tests/test_cli.py)."""
    import intertrack.synth.generate as generate
    from intertrack.cli.main import REPORT, main

    def fail(*a, **k):
        raise TaskError("synth interaction 4", 4, None, "WorkerDied", "a worker process died", "Traceback: in the worker")

    monkeypatch.setattr(generate, "generate_dataset", fail)
    assert main(["synth", "--out", str(tmp_path / "ds"), "--sequences", "1"]) == 1
    err = capsys.readouterr().err
    assert "synth interaction 4: WorkerDied: a worker process died" in err and "Traceback" in err
    assert err.strip().splitlines()[-1] == REPORT.strip().splitlines()[-1]


def _sleep_and_record(item: tuple) -> int:
    """Write this process's pid to ``path``, sleep, and (given ``started``) return only once that
    many tasks have written theirs."""
    path, seconds, *started = item
    with open(path, "a") as f:
        f.write(f"{os.getpid()}\n")
    time.sleep(seconds)
    while started and len(Path(path).read_text().split()) < started[0]:
        time.sleep(0.05)
    return os.getpid()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with contextlib.suppress(OSError):  # a zombie (exited, not yet reaped) counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    return True


def _wait_until(cond, timeout: float):
    """Poll ``cond()`` every 0.1 s; its first truthy value, or None after ``timeout`` seconds."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        if value := cond():
            return value
        time.sleep(0.1)
    return None


def _pids_written(path: Path, n: int, timeout: float = 60.0) -> list[int]:
    def written():
        pids = [int(x) for x in path.read_text().split()] if path.is_file() else []
        return pids if len(pids) >= n else None

    if (pids := _wait_until(written, timeout)) is None:
        raise AssertionError(f"the tasks did not start in {timeout} s")
    return pids


def _gone(pids: list[int], timeout: float) -> bool:
    return bool(_wait_until(lambda: not any(_alive(p) for p in pids), timeout))


def test_stopping_early_terminates_the_running_tasks(tmp_path):
    """A caller that stops reading after the first result (or is interrupted): the task still running
    beside it (a minute long) is terminated, not waited for."""
    log = tmp_path / "pids.txt"
    t0 = time.time()
    results = map_tasks(_sleep_and_record, [(str(log), 0.0, 2)] + [(str(log), 60.0)] * 3, workers=2, progress=False)
    next(results)
    results.close()  # what a break out of the caller's loop, or an exception in it, does
    pids = [int(x) for x in log.read_text().split()]
    assert len(pids) == 2 and _gone(pids, 10), "a running task survived the caller's stop"
    assert time.time() - t0 < 45


def test_a_killed_callers_pool_processes_exit(tmp_path):
    """The caller killed (SIGKILL: no cleanup at all) while its two workers run minute-long tasks: they
    notice and exit within seconds instead of running on, and starting the next tasks, orphaned."""
    import signal
    import subprocess

    log = tmp_path / "pids.txt"
    code = ("import sys; sys.path.insert(0, sys.argv[1]); from test_engine import _sleep_and_record; "
            "from intertrack.engine import map_tasks; "
            "list(map_tasks(_sleep_and_record, [(sys.argv[2], 60.0)] * 4, workers=2, progress=False))")  # fmt: skip
    caller = subprocess.Popen([sys.executable, "-c", code, str(Path(__file__).parent), str(log)])
    try:
        pids = _pids_written(log, 2)
        assert all(_alive(p) for p in pids)
        caller.send_signal(signal.SIGKILL)
        caller.wait(10)
        assert _gone(pids, 10), "the pool processes outlived their caller"
        assert len(log.read_text().split()) == 2  # and started no further task (nothing is left to start one)
    finally:
        caller.kill()
