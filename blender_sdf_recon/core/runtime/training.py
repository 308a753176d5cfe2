"""The bookkeeping every training and fitting loop shares (no torch here).

Each learned model keeps its own step — what a batch is, its loss, its optimiser — because
those are the model; what every loop did alike, and now does through one :class:`Loop`, is
the rest: counting steps against the planned total, moving the progress bar (and honouring a
cancel between its updates, within one step), the running mean of the loss that the bar shows,
and the per-epoch records (mean loss, training seconds so far) timed without whatever a
caller runs between epochs (a validation, an ``on_epoch`` callback). Distributed training
hands in its own ``report`` and ``check`` (a rank must not stop alone: its cancel travels
with the next all-reduce).

Nothing here draws a random number or touches a tensor, so moving a loop onto it leaves its
numbers as they were.
"""

from __future__ import annotations

import contextlib
import time

from ..progress import ensure


class Loop:
    """One training (or fitting) run's steps.

    ``total_steps``: the steps planned (the bar's 100 %). ``every``: report to the bar on
    every ``every``-th step (and on the last); between reports each step only checks for a
    cancel. ``first``: whether the first step of each run of ``every`` reports (steps 1,
    1 + every, ...) rather than its last (every, 2 * every, ...). ``window``: the running loss
    restarts after each report (a mean over the steps since the last one) instead of at each
    epoch.
    """

    def __init__(self, progress=None, total_steps: int = 1, phase: str = "training",
                 every: int = 1, first: bool = True, window: bool = False, report=None,
                 check=None):
        self.progress = ensure(progress)
        self.total_steps = max(1, int(total_steps))
        self.phase = phase
        self.every = max(1, int(every))
        self.first = first
        self.window = window
        self._report = report if report is not None else self.progress.update
        self._check = check if check is not None else self.progress.check
        self.step = 0
        #: training seconds: the time inside :meth:`epoch` blocks
        self.seconds = 0.0
        #: the first step's loss (before any update), None until a step ran
        self.first_loss: float | None = None
        #: per finished epoch: its mean loss, and the training seconds when it ended
        self.epoch_loss: list[float] = []
        self.epoch_seconds: list[float] = []
        self._sum = 0.0
        self._count = 0
        self._t0 = time.perf_counter()

    @property
    def running(self) -> float:
        """The mean loss of this epoch's (or window's) steps so far."""
        return self._sum / self._count if self._count else float("nan")

    @property
    def done(self) -> bool:
        return self.step >= self.total_steps

    def check(self) -> None:
        """Raise :class:`~..progress.Cancelled` if the job was cancelled."""
        self._check()

    def batches(self, order, batch: int, steps: int):
        """The rows of each of ``steps`` batches of ``batch`` from ``order`` (an epoch's
        permutation), checking for a cancel before each."""
        for b in range(steps):
            self.check()
            yield order[b * batch:(b + 1) * batch]

    def update(self, fraction: float | None = None, **kw) -> None:
        """Move the bar now (``fraction`` of the run; default: the steps done)."""
        self._report(self.phase, self.step / self.total_steps if fraction is None else fraction,
                     **kw)

    @contextlib.contextmanager
    def epoch(self):
        """One epoch: its steps' mean loss and the training time at its end are recorded
        when the block ends normally (a cancel or error records nothing)."""
        self.epoch_start()
        yield self
        self.epoch_end()

    def epoch_start(self) -> None:
        """Start an epoch (for loops whose epochs a ``with`` block does not fit)."""
        self._t0 = time.perf_counter()
        self._sum, self._count = 0.0, 0

    def epoch_end(self) -> float:
        """End the epoch :meth:`epoch_start` began: record and return its mean loss."""
        self.seconds += time.perf_counter() - self._t0
        mean = self._sum / max(self._count, 1)
        self.epoch_loss.append(mean)
        self.epoch_seconds.append(self.seconds)
        return mean

    def stepped(self, loss: float, detail: str = "", shown: float | None = None,
                **extra) -> float | None:
        """Count one finished step of loss ``loss``; report it to the bar when it is due
        (with ``train_loss`` = the running mean, or ``shown``), else check for a cancel.
        Returns the loss reported, or None."""
        loss = float(loss)
        if self.first_loss is None:
            self.first_loss = loss
        self.step += 1
        self._sum += loss
        self._count += 1
        phase_step = (self.step - 1) if self.first else self.step
        if phase_step % self.every and self.step != self.total_steps:
            self.check()
            return None
        value = self.running if shown is None else float(shown)
        self.update(detail=detail, train_loss=value, **extra)
        if self.window:
            self._sum, self._count = 0.0, 0
        return value
