"""A server for tests/test_lockstep.py, importable by the spawned worker processes (a test module's own classes
would drag the test module into every worker)."""

from __future__ import annotations

import os

from mango_data.errors import MangoError


class Recorder:
    """Answers with its share and the process it runs in; fails or dies on request."""

    def __init__(self, share: int, fail_building: bool = False) -> None:
        if fail_building:
            raise RuntimeError(f"worker {share} cannot start:\n  no such device")
        self.share = share
        self.calls = 0

    def where(self, x: int) -> tuple[int, int, int, int]:
        self.calls += 1
        return self.share, x, self.calls, os.getpid()

    def fail(self) -> None:
        raise ValueError("a bad\nvalue")

    def refuse(self) -> None:
        raise MangoError(f"share {self.share}: refused")

    def die(self) -> None:
        os._exit(3)

    def close(self) -> None:
        pass
