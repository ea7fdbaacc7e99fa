"""One progress bar for long work (rich), silent when disabled (no terminal, ``--json``)."""

from __future__ import annotations


class ProgressBar:
    """``advance(n, status)`` moves the bar by ``n`` of ``total``; ``close()`` removes it."""

    def __init__(self, enabled: bool, total: float, label: str):
        self._bar = None
        self._label = label
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import Progress

        # on stderr: stdout stays for results (rich draws nothing where stderr is no terminal)
        self._bar = Progress(console=Console(stderr=True), transient=True)
        self._bar.start()
        self._task = self._bar.add_task(label, total=total)

    def advance(self, n: float, status: str | None = None) -> None:
        if self._bar is None:
            return
        description = f"{self._label} {status}" if status else self._label
        self._bar.update(self._task, advance=n, description=description)
        if self._bar.tasks[self._task].finished:
            self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
