"""Run many specs, cached by spec hash, in this process, local worker processes or a Dask cluster.

::

    from lmpcc.simulation import SimulationSpec
    from lmpcc.study.cache import RunCache
    from lmpcc.study.runner import Runner
    from lmpcc.study.tasks import simulate_task

    with Runner(RunCache("runs/study"), jobs=2) as runner:          # or scheduler="tcp://host:8786"
        records = runner.run([SimulationSpec(speed_kmh=v) for v in (50, 60)], simulate_task)
    for r in records:
        print(r.state, r.folder, r.result["passed"] if r.result else r.error)

A *task* is a top-level (importable, picklable) function ``task(spec) -> TaskOutput``. For each spec the
runner first asks the cache (:class:`lmpcc.study.cache.RunCache`): a complete run with the same
spec key is not redone (``force=True`` redoes it). The others run

- in this process, one after the other, when ``jobs == 1`` and no scheduler is given;
- on an embedded Dask ``LocalCluster`` of ``jobs`` single-threaded worker processes (started on first
  need, closed with the runner; no set-up);
- on an existing Dask cluster with ``scheduler="tcp://HOST:PORT"`` (``dask scheduler`` / ``dask worker``).

Results and files come back to the client over the futures and are written there, so workers need no
shared disk. A worker lost mid-run is retried on another (Dask's ``allowed-failures``, 3 by default).

An existing cluster is checked before any run: the scheduler must answer Dask's handshake within
``connect_timeout`` (a port that accepts TCP but is something else, or answers garbage, is a
:class:`SchedulerError`, not a silent hang), and at least one worker must join within ``worker_timeout``
(else :class:`SchedulerError`: a cluster without workers runs nothing). The connection is made in a helper
thread, so SIGINT / SIGTERM stop the wait at once. When every worker is lost mid-run and none comes back
within ``worker_timeout``, the runs not done are ``not_run`` (they never ran: they are not failures) and
:attr:`Runner.lost` says why.

Interrupts: inside the runner SIGINT / SIGTERM are recorded (:mod:`lmpcc.interrupt`); the runner then
cancels what is pending or running, closes its local workers (no child process is left; the embedded
cluster's workers also exit when this process is killed) and returns. Every record says what happened
(``state``): ``cached``, ``done``, ``error`` (the task raised; ``error`` holds the message),
``interrupted`` (stopped mid-run: not cached) or ``not_run``. :attr:`Runner.interrupted` holds the signal.
A full disk while storing a result (:class:`lmpcc.io.DiskFullError`) stops the runner and is raised: the
remaining runs could not be stored either.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lmpcc import interrupt
from lmpcc.study.cache import RunCache, TaskOutput, spec_key
from lmpcc.io import DiskFullError

__all__ = ["STATES", "RunRecord", "Runner", "SchedulerError", "start_local_cluster"]

STATES = ("cached", "done", "error", "interrupted", "not_run")
"""Values of :attr:`RunRecord.state`."""


class SchedulerError(ValueError):
    """The Dask scheduler cannot be reached or used (the message names the address)."""


@dataclass
class RunRecord:
    """One spec's outcome: ``state`` (:data:`STATES`), its cache ``key`` and ``folder`` (None without a
    cache), the task's ``result`` (None unless cached or done) and the ``error`` message."""

    spec: Any
    key: str
    folder: Path | None
    state: str = "not_run"
    result: dict[str, Any] | None = None
    error: str | None = None

    @property
    def complete(self) -> bool:
        """A result is there (cached or done)."""
        return self.state in ("cached", "done")


def _execute(task: Callable[[Any], TaskOutput], spec: Any) -> TaskOutput:
    out = task(spec)
    if not isinstance(out, TaskOutput):
        raise TypeError(f"task {getattr(task, '__name__', task)!r} returned {type(out).__name__}, expected TaskOutput")
    return out


class Runner:
    """Cached execution of specs (module docstring).

    Args:
        cache: where complete runs are stored and looked up; ``None``: nothing is cached or written.
        jobs: local worker processes (>= 1; 1: in this process). Ignored with ``scheduler``.
        scheduler: address of an existing Dask scheduler (``tcp://HOST:PORT``).
        force: redo runs that are in the cache.
        progress: a tqdm bar over the runs of each :meth:`run` call.
        desc: the bar's label.
        log: receives one-line notes (cached runs skipped, cluster started); ``None``: silent.
        connect_timeout: seconds to wait for the scheduler's handshake.
        worker_timeout: with ``scheduler``: seconds to wait for a first worker before any run
            (:class:`SchedulerError`), and for one to come back when all are lost mid-run (the runs not done
            are then ``not_run``, :attr:`lost` says why) instead of waiting for ever.
        tracker: told of each run as it ends (``tracker.record(record)``: cached ones when found, the others
            as they finish or fail; :class:`lmpcc.study.progress.RunTracker`); None: nobody.
    """

    def __init__(
        self,
        cache: RunCache | None = None,
        *,
        jobs: int = 1,
        scheduler: str | None = None,
        force: bool = False,
        progress: bool = False,
        desc: str = "runs",
        log: Callable[[str], None] | None = None,
        connect_timeout: float = 20.0,
        worker_timeout: float = 120.0,
        tracker: Any = None,
    ) -> None:
        if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
            raise ValueError(f"--jobs = {jobs!r} is invalid: expected an integer >= 1")
        self.cache = cache
        self.jobs = jobs
        self.scheduler = scheduler
        self.force = force
        self.progress = progress
        self.desc = desc
        self.log = log
        self.connect_timeout = connect_timeout
        self.worker_timeout = worker_timeout
        self.tracker = tracker
        self.interrupted: int | None = None
        self.lost: str | None = None
        self._client: Any = None
        self._cluster: Any = None
        self._stops: Any = None

    # ---- life cycle ------------------------------------------------------------------------------
    def __enter__(self) -> Runner:
        self._stops = interrupt.stop_on_signals()
        self._stops.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        try:
            self.close()
        finally:
            stops, self._stops = self._stops, None
            if stops is not None:
                stops.__exit__(*exc)

    def close(self) -> None:
        """Close the Dask client and the embedded cluster (its worker processes end)."""
        client, cluster = self._client, self._cluster
        self._client = self._cluster = None
        if client is not None:
            try:
                client.close(timeout=5)
            except Exception:  # noqa: BLE001 -- closing a broken connection must not mask the result
                pass
        if cluster is not None:
            try:
                cluster.close(timeout=10)
            except Exception:  # noqa: BLE001
                pass

    @property
    def backend(self) -> str:
        """``"inline"``, ``"local"`` (embedded LocalCluster) or the scheduler address."""
        return self.scheduler or ("inline" if self.jobs == 1 else "local")

    def _note(self, text: str) -> None:
        if self.log is not None:
            self.log(text)

    def _dask_client(self) -> Any:
        if self._client is not None:
            return self._client
        try:
            from distributed import Client
        except ImportError as exc:  # pragma: no cover -- a dependency of lmpcc
            raise SchedulerError(f"Dask is not installed ({exc}); pip install 'dask[distributed]'") from None
        if self.scheduler is not None:
            client = self._connect(Client)
            if client is None:
                return None
            self._client = client
            n = self._wait_for_workers(client)
            if n is None:
                return None
            self._note(f"connected to {self.scheduler} ({n} worker(s))")
            return self._client
        self._cluster = start_local_cluster(self.jobs)
        self._client = Client(self._cluster)
        self._note(f"started {self.jobs} local worker process(es)")
        return self._client

    def _connect(self, client_cls: Any) -> Any:
        """A client of ``self.scheduler``, made in a helper thread: distributed's own timeout does not cover
        the handshake (a port that accepts TCP and never answers blocked for good, and swallowed SIGTERM),
        and a peer that answers garbage raised from deep inside (a 3 EiB allocation). None when a signal
        stopped the wait; :class:`SchedulerError` when no Dask scheduler answered within ``connect_timeout``."""
        where = f"--scheduler = {self.scheduler!r}"
        hint = "start one with 'dask scheduler' and workers with 'dask worker ADDRESS'"
        box: dict[str, Any] = {}

        def connect() -> None:
            try:
                box["client"] = client_cls(self.scheduler, timeout=f"{self.connect_timeout}s")
            except BaseException as exc:  # noqa: BLE001 -- reported to the waiting thread below
                box["error"] = exc

        thread = threading.Thread(target=connect, name="lmpcc-dask-connect", daemon=True)
        thread.start()
        deadline = time.monotonic() + self.connect_timeout + 2.0
        while thread.is_alive():
            if interrupt.requested() is not None:
                self._abandon(thread, box)
                return None
            if time.monotonic() > deadline:
                self._abandon(thread, box)
                raise SchedulerError(
                    f"{where}: no Dask handshake within {self.connect_timeout:g} s (something accepts connections "
                    f"there but does not answer as a Dask scheduler); {hint}")
            thread.join(0.1)
        if "error" in box:
            exc = box["error"]
            if isinstance(exc, (OSError, TimeoutError, ValueError)):
                raise SchedulerError(f"{where}: cannot connect ({type(exc).__name__}: {exc}); {hint}") from None
            raise SchedulerError(
                f"{where}: the peer does not speak Dask's protocol ({type(exc).__name__}: {str(exc)[:200]}); {hint}"
            ) from None
        return box["client"]

    @staticmethod
    def _abandon(thread: threading.Thread, box: dict[str, Any]) -> None:
        """Leave a connection attempt that hangs (its thread is a daemon); close its client should it come."""

        def closer() -> None:
            thread.join()
            client = box.get("client")
            if client is not None:
                # best effort: the connection being dropped is the state that brought us here
                with contextlib.suppress(Exception):
                    client.close(timeout=2)

        threading.Thread(target=closer, daemon=True).start()

    def _wait_for_workers(self, client: Any) -> int | None:
        """Workers of the connected cluster after waiting up to ``worker_timeout`` for the first (None when a
        signal stopped the wait); :class:`SchedulerError` when none joined: a cluster without workers runs
        nothing, and its runs must not be reported as failed."""
        deadline, noted = time.monotonic() + self.worker_timeout, False
        while True:
            n = len(client.nthreads())
            if n:
                return n
            if interrupt.requested() is not None:
                return None
            if time.monotonic() > deadline:
                self.close()
                raise SchedulerError(
                    f"--scheduler = {self.scheduler!r}: no Dask worker joined within {self.worker_timeout:g} s; "
                    f"start one with 'dask worker {self.scheduler}'")
            if not noted:
                self._note(f"connected to {self.scheduler}, which has no worker yet: waiting up to "
                           f"{self.worker_timeout:g} s for one ('dask worker {self.scheduler}')")
                noted = True
            time.sleep(0.2)

    # ---- running ---------------------------------------------------------------------------------
    def run(self, specs: Sequence[Any], task: Callable[[Any], TaskOutput]) -> list[RunRecord]:
        """Records for ``specs`` (same order; identical specs share one run), running what is not cached."""
        with interrupt.stop_on_signals():
            return self._run(list(specs), task)

    def _run(self, specs: list[Any], task: Callable[[Any], TaskOutput]) -> list[RunRecord]:
        records: list[RunRecord] = []
        by_key: dict[str, RunRecord] = {}
        todo: list[RunRecord] = []
        for spec in specs:
            key = spec_key(spec)
            if key in by_key:
                records.append(by_key[key])
                continue
            rec = RunRecord(spec, key, self.cache.folder(spec, key) if self.cache is not None else None)
            if self.cache is not None and not self.force:
                cached = self.cache.get(spec, key)
                if cached is not None:
                    rec.state, rec.result = "cached", cached
            if rec.state != "cached":
                todo.append(rec)
            by_key[key] = rec
            records.append(rec)
        n_cached = len(by_key) - len(todo)
        for rec in by_key.values():
            if rec.state == "cached":
                self._tell(rec)
        if n_cached:
            self._note(f"{n_cached} of {len(by_key)} run(s) already complete in {self.cache.root} (same spec): "
                       "skipped (--force redoes them)")
        if self.lost is not None:  # the cluster lost its workers in an earlier call: these cannot run either
            for rec in todo:
                rec.state, rec.error = "not_run", self.lost
            return records
        if not todo or self.interrupted is not None:
            return records
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=len(todo), desc=self.desc, unit="run")
        try:
            if self.scheduler is None and self.jobs == 1:
                self._run_inline(todo, task, bar)
            else:
                self._run_dask(todo, task, bar)
        finally:
            if bar is not None:
                bar.close()
        return records

    def _finish(self, rec: RunRecord, out: TaskOutput) -> None:
        if self.cache is not None:
            self.cache.put(rec.spec, out, rec.key)
        rec.state, rec.result = "done", out.result

    def _tell(self, rec: RunRecord) -> None:
        if self.tracker is not None:
            self.tracker.record(rec)

    def _run_inline(self, todo: list[RunRecord], task: Callable[[Any], TaskOutput], bar: Any) -> None:
        for rec in todo:
            if interrupt.requested() is not None:
                break
            try:
                out = _execute(task, rec.spec)
            except Exception as exc:  # noqa: BLE001 -- one broken run is reported, the others go on
                rec.state, rec.error = "error", f"{type(exc).__name__}: {exc}"
            else:
                if interrupt.requested() is not None:
                    rec.state = "interrupted"  # stopped mid-run: its partial result is not a cached run
                    break
                try:
                    self._finish(rec, out)
                except DiskFullError:
                    raise
                except Exception as exc:  # noqa: BLE001 -- e.g. a foreign folder where the run would go
                    rec.state, rec.error = "error", f"{type(exc).__name__}: {exc}"
            self._tell(rec)
            if bar is not None:
                bar.update(1)
        self.interrupted = interrupt.requested()

    def _run_dask(self, todo: list[RunRecord], task: Callable[[Any], TaskOutput], bar: Any) -> None:
        client = self._dask_client()
        if client is None:  # a signal stopped the connection or the wait for a worker
            for rec in todo:
                rec.state = "interrupted"
            self.interrupted = interrupt.requested()
            self.close()
            return
        futures = {
            client.submit(_execute, task, rec.spec, key=f"lmpcc-run-{rec.key[:16]}-{uuid.uuid4().hex[:8]}",
                          pure=False): rec
            for rec in todo
        }
        pending = dict(futures)
        last_check, no_workers_since = time.monotonic(), None
        try:
            while pending:
                if interrupt.requested() is not None:
                    break
                done = [f for f in pending if f.done()]
                if not done:
                    now = time.monotonic()
                    if self.scheduler is not None and now - last_check > 1.0:
                        last_check = now
                        if client.nthreads():
                            no_workers_since = None
                        elif no_workers_since is None:
                            no_workers_since = now
                        elif now - no_workers_since > self.worker_timeout:
                            self.lost = (f"every Dask worker of {self.scheduler} was lost and none came back within "
                                         f"{self.worker_timeout:g} s; {len(pending)} run(s) not run (start one with "
                                         f"'dask worker {self.scheduler}' and rerun: the runs done are kept)")
                            for rec in pending.values():
                                rec.state, rec.error = "not_run", self.lost
                            self._note(self.lost)
                            client.cancel(list(pending), force=True)
                            pending.clear()
                            break
                    time.sleep(0.05)
                    continue
                for fut in done:
                    rec = pending.pop(fut)
                    if fut.status == "finished":
                        try:
                            self._finish(rec, fut.result())
                        except DiskFullError:
                            raise
                        except Exception as exc:  # noqa: BLE001 -- e.g. a result that cannot be stored
                            rec.state, rec.error = "error", f"{type(exc).__name__}: {exc}"
                    else:
                        try:
                            exc = fut.exception()
                            rec.error = f"{type(exc).__name__}: {exc}"
                        except Exception as err:  # noqa: BLE001 -- cancelled futures raise here
                            rec.error = f"{type(err).__name__}: {err}"
                        rec.state = "error"
                    self._tell(rec)
                    if bar is not None:
                        bar.update(1)
        finally:
            if pending:
                for rec in pending.values():
                    rec.state = "interrupted" if interrupt.requested() is not None else "not_run"
                try:
                    client.cancel(list(pending), force=True)
                except Exception:  # noqa: BLE001
                    pass
            self.interrupted = interrupt.requested()
            if self.interrupted is not None:
                # Stop the embedded workers now (their runs are abandoned); a remote cluster keeps its
                # workers, the cancelled futures are released there.
                self.close()


def start_local_cluster(jobs: int) -> Any:
    """An embedded Dask ``LocalCluster`` of ``jobs`` single-threaded worker processes (the runner's, or one
    a caller keeps for several runners and passes on as ``scheduler=cluster.scheduler_address``, so that the
    workers, their imports and their built controllers live across them; the caller closes it).

    Single-threaded numerics in each worker; the workers ignore a terminal's Ctrl-C (this process handles it
    and closes them)."""
    from distributed import LocalCluster

    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    previous = signal.getsignal(signal.SIGINT) if _main_thread() else None
    if previous is not None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        return LocalCluster(
            n_workers=jobs,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            # no dashboard; the scheduler's small HTTP server on a free port, not a busy 8787
            scheduler_kwargs={"dashboard": False, "dashboard_address": ":0"},
            silence_logs=logging.ERROR,
        )
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
