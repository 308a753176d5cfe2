"""Drawing shared by the panels and the preferences: a running job's progress, wrapped text."""

from __future__ import annotations

import textwrap


def job_lines(state) -> tuple[str, list[str]]:
    """The progress bar's text and the lines under it, each short enough for the sidebar:
    "9.7% training" / "epoch 41 of 1000" / "46 s, about 422 s left" / "loss 0.01361"."""
    bar = f"{100 * state.fraction:.0f}% {state.phase}"
    lines = [state.detail] if state.detail else []
    eta = state.eta
    lines.append(f"{state.elapsed:.0f} s" + (f", about {eta:.0f} s left" if eta is not None
                                             else ""))
    if state.train_loss is not None:
        val = f" (val {state.val_loss:.5f})" if state.val_loss is not None else ""
        lines.append(f"loss {state.train_loss:.5f}{val}")
    elif state.val_loss is not None:
        lines.append(f"val loss {state.val_loss:.5f}")
    return bar, lines


def draw_job(layout, job) -> None:
    """A running job: its progress bar, the lines under it and a Cancel button."""
    _, state = job.progress.snapshot()
    bar, lines = job_lines(state)
    col = layout.column(align=True)
    col.progress(factor=state.fraction, type="BAR", text=bar)
    for line in lines:
        col.label(text=line)
    op = layout.operator("sdf_recon.cancel", text="Cancel", icon="CANCEL")
    op.object_name = job.key


def wrapped(layout, text: str, width: int = 70, icon: str = "NONE") -> None:
    """``text`` as labels of at most ``width`` characters (Blender does not wrap labels); the
    icon on the first."""
    for i, line in enumerate(textwrap.wrap(text, width) or [""]):
        layout.label(text=line, icon=icon if i == 0 else "BLANK1" if icon != "NONE" else "NONE")
