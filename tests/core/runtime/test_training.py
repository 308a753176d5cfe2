"""The training loops' shared bookkeeping (core.runtime.training.Loop)."""

import math

import pytest

from blender_sdf_recon.core.progress import Cancelled, Progress
from blender_sdf_recon.core.runtime.training import Loop


class Recorder(Progress):
    def __init__(self):
        super().__init__()
        self.updates, self.checks = [], 0

    def update(self, phase=None, fraction=0.0, detail=None, **losses):
        self.updates.append((phase, fraction, detail, losses))
        return super().update(phase, fraction, detail, **losses)

    def check(self):
        self.checks += 1
        return super().check()


def test_epochs_record_their_mean_loss_and_report_every_step_by_default():
    rec = Recorder()
    loop = Loop(rec, total_steps=4)
    for epoch in range(2):
        with loop.epoch():
            for b in range(2):
                loop.stepped(float(epoch * 10 + b), detail=f"epoch {epoch + 1}")
    assert loop.epoch_loss == [0.5, 10.5]
    assert len(loop.epoch_seconds) == 2 and loop.epoch_seconds[1] >= loop.epoch_seconds[0]
    assert loop.step == 4 and loop.done and loop.first_loss == 0.0
    # the running mean restarts each epoch: the bar shows this epoch's mean so far
    assert [u[3]["train_loss"] for u in rec.updates] == [0.0, 0.5, 10.0, 10.5]
    assert [u[1] for u in rec.updates] == [0.25, 0.5, 0.75, 1.0]
    assert {u[0] for u in rec.updates} == {"training"}


@pytest.mark.parametrize(("first", "reported"), [(True, [1, 5, 9, 10]), (False, [4, 8, 10])])
def test_every_nth_step_reports_and_the_others_only_check(first, reported):
    rec = Recorder()
    loop = Loop(rec, total_steps=10, every=4, first=first)
    steps = []
    for _ in range(10):
        if loop.stepped(1.0, detail="x") is not None:
            steps.append(loop.step)
    assert steps == reported  # the last step always reports
    assert len(rec.updates) == len(reported)
    assert rec.checks >= 10 - len(reported)


def test_a_window_averages_the_steps_since_the_last_report():
    loop = Loop(Recorder(), total_steps=6, every=2, first=False, window=True)
    shown = [loop.stepped(v) for v in (1.0, 3.0, 5.0, 7.0, 9.0, 11.0)]
    assert shown == [None, 2.0, None, 6.0, None, 10.0]


def test_shown_replaces_the_running_mean_on_the_bar():
    rec = Recorder()
    loop = Loop(rec, total_steps=2, phase="fitting")
    loop.stepped(4.0, shown=-1.5)
    assert rec.updates[-1][0] == "fitting" and rec.updates[-1][3]["train_loss"] == -1.5
    assert loop.running == 4.0


def test_a_cancel_is_seen_on_a_step_that_does_not_report():
    rec = Recorder()
    loop = Loop(rec, total_steps=100, every=50)
    loop.stepped(1.0)  # step 1 reports
    rec.cancel()
    with pytest.raises(Cancelled):
        loop.stepped(1.0)  # step 2 only checks


def test_a_cancelled_epoch_records_nothing_and_report_and_check_can_be_replaced():
    calls = []
    loop = Loop(None, total_steps=3, report=lambda phase, fraction, **kw: calls.append(
        (phase, fraction)), check=lambda: calls.append("check"))
    with pytest.raises(RuntimeError), loop.epoch():
        loop.stepped(2.0)
        raise RuntimeError("stop")
    assert loop.epoch_loss == [] and loop.seconds == 0.0
    loop.check()
    assert calls == [("training", 1 / 3), "check"]
    assert math.isnan(Loop().running)


def test_batches_slice_the_order_and_check_before_each():
    rec = Recorder()
    loop = Loop(rec, total_steps=3)
    assert [list(b) for b in loop.batches([5, 4, 3, 2, 1, 0, 9], 2, 3)] == [[5, 4], [3, 2], [1, 0]]
    assert rec.checks == 3
    rec.cancel()
    with pytest.raises(Cancelled):
        next(loop.batches([1, 2], 1, 2))
