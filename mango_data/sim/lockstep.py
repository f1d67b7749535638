"""Servers in worker processes, called in lockstep: the one mechanism behind every parallel evaluation.

``Lockstep(build, shares, what)`` makes one server per share: worker 0's, ``build(*shares[0])``, in this process,
and each other worker's, ``build(*shares[w])``, in a process of its own, started by spawn (never fork: the caller
may already run torch's or Ray's threads, and a forked child can hang on their locks). ``call({w: (method,
args)})`` sends every spawned worker its message first, calls worker 0's method here while they work, then
collects their answers: the servers run at once on as many cores, and between two calls the caller does its own
work (one batched policy call). ``close`` closes every server, then joins the processes (killing one that does not
end in time).

A failure in any worker, this process's included, is the caller's one-line MangoError: a MangoError's own text, any
other exception's type and message on one line, prefixed with ``what``; a worker process that dies is one too. So an
evaluation fails the same way whatever its number of workers.

``mango_learn.evaluation.env_pool`` (OGBench's locomotion envs, several episodes per worker) and
``mango_data.sim.maniskill_rollout`` (one ManiSkill env per worker) are built on it.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable
from typing import Any

from mango_data.errors import MangoError, one_line

CLOSE_TIMEOUT_S = 30  # a worker that has not ended this long after "close" is killed


def _failure(what: str, exc: Exception) -> str:
    return str(exc) if isinstance(exc, MangoError) else f"{what}: {type(exc).__name__}: {one_line(exc)}"


def _serve(conn: Any, build: Callable[..., Any], args: tuple, what: str) -> None:
    """A worker process: builds its server, then answers ``(method, args)`` messages with ``("ok", result)`` or
    ``("error", message)`` until ``("close", ())``."""
    try:
        server = build(*args)
    except Exception as exc:
        conn.send(("error", _failure(what, exc)))
        return
    conn.send(("ok", None))
    try:
        while True:
            method, call_args = conn.recv()
            if method == "close":
                break
            try:
                conn.send(("ok", getattr(server, method)(*call_args)))
            except Exception as exc:  # the server's or its simulator's failure: reported, never a hung caller
                conn.send(("error", _failure(what, exc)))
    finally:
        server.close()
    conn.send(("ok", None))


class Lockstep:
    """One server per share (worker 0 here, the others spawned); ``call`` addresses them by worker number."""

    def __init__(self, build: Callable[..., Any], shares: list[tuple], what: str) -> None:
        if not shares:
            raise MangoError(f"{what}: no workers to start")
        self.what = what
        self.size = len(shares)
        self.local: Any = None
        self.conns: list[Any] = []  # worker w >= 1 answers on conns[w - 1]
        self.procs: list[Any] = []
        ctx = mp.get_context("spawn")
        try:
            for args in shares[1:]:
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_serve, args=(child, build, args, what), daemon=True)
                proc.start()
                child.close()
                self.conns.append(parent)
                self.procs.append(proc)
            self.local = self._here(build, *shares[0])  # built while the workers start
            for conn in self.conns:
                self._answer(conn)
        except BaseException:
            self.close()
            raise

    def _here(self, function: Callable[..., Any], *args: Any) -> Any:
        try:
            return function(*args)
        except Exception as exc:
            raise MangoError(_failure(self.what, exc)) from None

    def _answer(self, conn: Any) -> Any:
        try:
            status, value = conn.recv()
        except (EOFError, OSError):
            raise MangoError(f"{self.what}: an evaluation worker process exited unexpectedly") from None
        if status == "error":
            raise MangoError(value)
        return value

    def call(self, calls: dict[int, tuple[str, tuple]]) -> dict[int, Any]:
        """``{worker: (method, args)}`` → ``{worker: result}``: the spawned workers' messages sent first, worker
        0's call made here while they work, then their answers collected."""
        assert self.local is not None, "closed"
        sent = []
        for w, message in calls.items():
            if w:
                try:
                    self.conns[w - 1].send(message)
                except OSError:
                    raise MangoError(f"{self.what}: an evaluation worker process exited unexpectedly") from None
                sent.append(w)
        answers, failure = {}, None
        if 0 in calls:
            try:
                answers[0] = self._here(getattr(self.local, calls[0][0]), *calls[0][1])
            except MangoError as exc:
                failure = exc
        for w in sent:  # every answer read, even after a failure, so that no reply waits in a pipe for the next call
            try:
                answers[w] = self._answer(self.conns[w - 1])
            except MangoError as exc:
                failure = failure or exc
        if failure is not None:
            raise failure
        return answers

    def close(self) -> None:
        try:
            if self.local is not None:
                local, self.local = self.local, None
                local.close()
        finally:
            self._close_workers()

    def _close_workers(self) -> None:
        for conn in self.conns:
            try:
                conn.send(("close", ()))
                conn.recv()
            except (OSError, EOFError):
                pass
        for proc in self.procs:
            proc.join(timeout=CLOSE_TIMEOUT_S)
            if proc.is_alive():
                proc.kill()
                proc.join()
        self.conns, self.procs = [], []

    def __enter__(self) -> Lockstep:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
