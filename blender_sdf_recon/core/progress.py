"""Progress reporting and cooperative cancellation for long computations.

Core functions take an optional :class:`Progress`. They call :meth:`Progress.update` at phase
changes and inside loops, and :meth:`Progress.check` often enough (well under a second apart) that
a cancel request takes effect promptly. ``Progress`` is thread-safe: a worker thread updates it,
the UI thread reads :meth:`snapshot`.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, replace

from .errors import Cancelled, Terminated

#: the signal the command line was asked to stop by (SIGTERM, SIGHUP), 0 when none: every
#: progress check raises :class:`Terminated` once it is set (see :func:`request_stop`)
_STOP = [0]


def request_stop(signum: int) -> None:
    """Make every progress check raise :class:`Terminated` from now on (the command line's
    SIGTERM and SIGHUP handler; 0 clears it)."""
    _STOP[0] = int(signum)


def stop_requested() -> int:
    return _STOP[0]


@dataclass(frozen=True)
class ProgressState:
    phase: str = "starting"
    #: fraction of the whole job done, 0..1
    fraction: float = 0.0
    #: free text shown next to the phase, e.g. "epoch 3 of 100"
    detail: str = ""
    train_loss: float | None = None
    val_loss: float | None = None
    started: float = field(default_factory=time.monotonic)
    updated: float = field(default_factory=time.monotonic)

    @property
    def elapsed(self) -> float:
        return self.updated - self.started

    @property
    def eta(self) -> float | None:
        """Seconds left, extrapolated from the fraction done; None until there is a basis."""
        if self.fraction <= 0.02 or self.fraction >= 1.0:
            return None
        return self.elapsed * (1.0 - self.fraction) / self.fraction

    def line(self) -> str:
        """One line for a status bar or a log."""
        parts = [f"{self.phase}"]
        if self.detail:
            parts.append(self.detail)
        if self.train_loss is not None:
            parts.append(f"train {self.train_loss:.5f}")
        if self.val_loss is not None:
            parts.append(f"val {self.val_loss:.5f}")
        parts.append(f"{self.elapsed:.1f}s")
        eta = self.eta
        if eta is not None:
            parts.append(f"ETA {eta:.0f}s")
        return f"{self.fraction * 100:5.1f}% " + " | ".join(parts)


class Progress:
    """Thread-safe progress state plus a cancel flag.

    ``phase_weights`` maps phase names to their share of the whole job so that ``fraction`` given
    per phase (0..1 within the phase) becomes an overall fraction.
    """

    def __init__(self, phase_weights: dict[str, float] | None = None, echo=None):
        self._lock = threading.Lock()
        self._cancel = threading.Event()
        self._state = ProgressState()
        self._weights = dict(phase_weights or {})
        self._echo = echo
        self._last_echo = 0.0
        self._version = 0

    # -- worker side -------------------------------------------------------------------------
    def set_phases(self, phase_weights: dict[str, float]) -> None:
        total = sum(phase_weights.values()) or 1.0
        with self._lock:
            self._weights = {k: v / total for k, v in phase_weights.items()}

    def update(self, phase: str | None = None, fraction: float = 0.0, detail: str | None = None,
               **losses) -> None:
        """Report being ``fraction`` (0..1) through ``phase``."""
        with self._lock:
            st = self._state
            phase = phase or st.phase
            overall = self._overall(phase, min(max(fraction, 0.0), 1.0))
            # the overall fraction never goes backwards, whatever order phases report in
            changes = {"phase": phase, "fraction": max(overall, st.fraction),
                       "updated": time.monotonic()}
            if detail is not None:
                changes["detail"] = detail
            elif phase != st.phase:
                changes["detail"] = ""
            for key in ("train_loss", "val_loss"):
                if key in losses:
                    changes[key] = losses[key]
            self._state = replace(st, **changes)
            self._version += 1
            state = self._state
        if self._echo is not None:
            now = time.monotonic()
            if now - self._last_echo >= 1.0 or phase != st.phase:
                self._last_echo = now
                self._echo(state.line())
        self.check()

    def _overall(self, phase: str, fraction: float) -> float:
        if phase not in self._weights:
            return fraction if not self._weights else self._state.fraction
        done = 0.0
        for name, weight in self._weights.items():
            if name == phase:
                return done + weight * fraction
            done += weight
        return done

    def check(self) -> None:
        """Raise :class:`Cancelled` if a cancel was requested."""
        if _STOP[0]:
            raise Terminated(_STOP[0])
        if self._cancel.is_set():
            raise Cancelled()

    # -- controller side ---------------------------------------------------------------------
    def cancel(self) -> None:
        self._cancel.set()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def snapshot(self) -> tuple[int, ProgressState]:
        """(version, state): the version changes whenever the state does, so a UI can redraw
        only when something changed."""
        with self._lock:
            return self._version, self._state


class NullProgress(Progress):
    """Accepts updates and never cancels; the default for plain API calls."""

    def update(self, phase=None, fraction=0.0, detail=None, **losses) -> None:  # noqa: D102
        if _STOP[0]:
            raise Terminated(_STOP[0])


def ensure(progress: Progress | None) -> Progress:
    return progress if progress is not None else NullProgress()


class CheckOnly:
    """The progress of a helper step run inside another one (the Poisson indicator that signs
    neural samples, say): it passes a cancel through but reports nothing, so the bar keeps the
    outer step's phase."""

    def __init__(self, parent: Progress | None):
        self._parent = ensure(parent)

    def set_phases(self, phase_weights) -> None:
        pass

    def update(self, phase=None, fraction=0.0, detail=None, **losses) -> None:
        self._parent.check()

    def check(self) -> None:
        self._parent.check()


def cancellable(progress, fn, *args, poll: float = 0.05, **kwargs):
    """``fn(*args, **kwargs)``, with ``progress`` checked for a cancel every ``poll`` seconds
    while it runs: for one long call that cannot check by itself (a 30 M-entry permutation,
    a k-d tree build). It runs in a helper thread while this one waits; on a cancel this
    raises :class:`Cancelled` at once and the call finishes unseen, its result dropped. Only
    calls that release the GIL (torch operations, scipy's tree build, numpy copies) let the
    waiting thread check; scipy's connected_components does not, so it is not wrapped."""
    if progress is None:
        return fn(*args, **kwargs)
    progress.check()
    outcome = {}

    def run():
        try:
            outcome["value"] = fn(*args, **kwargs)
        except BaseException as exc:  # handed to the caller below
            outcome["error"] = exc

    helper = threading.Thread(target=run, name="sdf-recon-call", daemon=True)
    helper.start()
    while True:
        helper.join(poll)
        if not helper.is_alive():
            break
        progress.check()
    if "error" in outcome:
        raise outcome["error"]
    return outcome["value"]
