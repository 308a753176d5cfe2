"""Long work in a worker thread while Blender stays responsive.

A :class:`BackgroundTask` pairs the heavy part (``work(progress)``: numpy in, numpy out, never
bpy) with the main-thread part (``finish(result)``: build or change datablocks). The modal
operators drive one from a 0.1 s timer: ``poll()`` each tick, ``finish()`` when the worker is
done. Keeping this out of the operators lets scripts and tests drive exactly the same steps
(timers never fire under ``--background``).
"""

from __future__ import annotations

import queue
import time

import bpy

from .. import core
from ..core import jobs
from ..core.errors import Cancelled, SDFReconError
from ..core.eval.metrics import EVALUATION
from . import pipeline

RUNNING, FINISHED, CANCELLED, FAILED = "RUNNING", "FINISHED", "CANCELLED", "FAILED"


class BackgroundTask:
    """One job under ``key`` (an object name); refuses to start while another job with the same
    key runs (:class:`~..core.errors.JobBusyError`)."""

    def __init__(self, key: str, label: str, work, finish, describe=None):
        self.key, self.label = key, label
        self._work, self._finish = work, finish
        self._describe = describe or (lambda result: result.summary())
        self.job = None
        self.result_object = None
        self._seen_version = -1
        self._shown_at = -1e9

    def start(self) -> BackgroundTask:
        self.job = jobs.start(self.key, lambda progress: self._work(progress))
        return self

    #: seconds between two redraws of the progress at most: every redraw of a Blender window
    #: costs CPU the worker could use (a window drawn in software redrawn ten times a second
    #: slowed a training markedly; docs/benchmarks.md, *Measurements quoted in the code*)
    REDRAW_INTERVAL = 0.25

    def changed(self) -> bool:
        """True when the progress changed and the last redraw is REDRAW_INTERVAL old."""
        version, _ = self.job.progress.snapshot()
        now = time.monotonic()
        if version != self._seen_version and now - self._shown_at >= self.REDRAW_INTERVAL:
            self._seen_version, self._shown_at = version, now
            return True
        return False

    def status_line(self) -> str:
        _, state = self.job.progress.snapshot()
        return f"SDF Recon {self.label} {self.key}: {state.line()}"

    def request_cancel(self) -> None:
        """Ask the worker to stop without waiting (the UI keeps polling until it has)."""
        if self.job is not None:
            self.job.progress.cancel()

    def poll(self) -> str:
        job = self.job
        if job.running:
            return RUNNING
        # a cancel pressed while the last step finished still counts as a cancel
        if job.cancelled or job.progress.cancelled:
            return CANCELLED
        if job.error:
            return FAILED
        return FINISHED

    @property
    def error(self) -> str | None:
        return self.job.error if self.job is not None else None

    @property
    def result(self):
        return self.job.result if self.job is not None else None

    def finish(self):
        """Apply the result on the main thread; one call, after poll() said FINISHED."""
        if self.poll() != FINISHED:
            raise SDFReconError("the job has not finished.")
        try:
            self.result_object = self._finish(self.job.result)
        finally:
            jobs.forget(self.job)
        return self.result_object

    def cancel(self, timeout: float = 5.0) -> bool:
        """Stop the worker and wait for it; True when the thread is gone. Nothing was changed in
        the scene, so there is nothing to undo."""
        if self.job is None:
            return True
        gone = self.job.cancel(timeout)
        jobs.forget(self.job)
        return gone

    def release(self) -> None:
        """Forget the job after a failure or cancel (the thread has ended)."""
        if self.job is not None:
            self.job.join(5.0)
            jobs.forget(self.job)

    def run_blocking(self, progress):
        """Both parts on this thread (scripts, --background): returns the finished object."""
        existing = jobs.get(self.key)
        if existing is not None and existing.running:
            raise jobs.busy_error(self.key)
        self._blocking_result = self._work(progress)
        self.result_object = self._finish(self._blocking_result)
        return self.result_object

    def _outcome(self):
        """The work's result, from the thread or from a blocking run (None before either)."""
        return self.result if self.job is not None else getattr(self, "_blocking_result", None)

    @property
    def summary(self) -> str:
        result = self._outcome()
        return self._describe(result) if result is not None else ""

    @property
    def warning(self) -> str:
        """What went wrong without failing the job (a trained decoder that could not be
        saved, so Re-mesh is unavailable; a bounding box dominated by far points); empty when
        nothing did."""
        warnings = getattr(self._outcome(), "warnings", None)
        return " ".join(f"{w[0].upper()}{w[1:]}." for w in warnings) if warnings else ""


def reconstruction(obj, settings, hide_older: bool = True) -> BackgroundTask:
    """Reconstruct ``obj``: numpy copies are taken now, the result object is made at finish
    (hiding the older results of the same points unless ``hide_older`` is False)."""
    inputs = pipeline.job_inputs(obj, settings)
    inputs.extra["hide_older"] = hide_older
    return BackgroundTask(inputs.object_name, "reconstruct",
                          lambda progress: pipeline.run_job(inputs, progress),
                          lambda result: pipeline.finish_job(inputs, result))


class BatchTask(BackgroundTask):
    """Reconstruct Selected: one job (key :data:`pipeline.BATCH_KEY`) whose worker runs the
    objects one after another. Each result is inserted on the main thread as its object
    finishes (:meth:`step`, every modal tick), so a cancel keeps the objects finished so far;
    :meth:`finish` ends the batch in every state and returns its summary."""

    def __init__(self, items: list[pipeline.BatchItem]):
        self.items = items
        self.made: list = []
        self.summary_dict: dict | None = None
        self._finished = queue.SimpleQueue()
        super().__init__(pipeline.BATCH_KEY, "Reconstruct Selected",
                         lambda progress: pipeline.run_batch(self.items, progress,
                                                             self._deliver),
                         None)

    def _deliver(self, index, result, error, seconds) -> None:
        self._finished.put((index, result, error, seconds))

    def _refuse_busy(self) -> None:
        """An object whose own job runs (normals being estimated, a Reconstruct) fails here;
        a second batch is refused as a whole."""
        existing = jobs.get(self.key)
        if existing is not None and existing.running:
            raise jobs.busy_error(self.key)
        for item in self.items:
            job = jobs.get(item.object_name)
            if item.inputs is not None and job is not None and job.running:
                item.inputs, item.status = None, "failed"
                item.error = str(jobs.busy_error(item.object_name))

    def start(self) -> BatchTask:
        self._refuse_busy()
        return super().start()

    def status_line(self) -> str:
        _, state = self.job.progress.snapshot()
        return f"SDF Recon {self.label}: {state.line()}"

    def step(self) -> list:
        """Insert the results finished since the last call (main thread); the new objects."""
        made = []
        while True:
            try:
                index, result, error, seconds = self._finished.get_nowait()
            except queue.Empty:
                break
            obj = pipeline.finish_batch_item(self.items[index], result, error, seconds)
            if obj is not None:
                made.append(obj)
        self.made += made
        return made

    def finish(self, scene=None) -> dict:
        """After the worker ended (finished, cancelled or failed): insert what finished, note
        what did not, keep the summary on ``scene`` (default: the context's) and return it."""
        self.job.join(5.0)
        self.step()
        stopped = self.poll() == CANCELLED
        left = pipeline.mark_unfinished(self.items, None if stopped else self.job.error)
        jobs.forget(self.job)
        # a cancel pressed as the last object finished stopped nothing
        cancelled = stopped and left > 0
        return self._summarise(scene, cancelled)

    def _summarise(self, scene, cancelled: bool) -> dict:
        self.summary_dict = pipeline.batch_summary_of(self.items, cancelled)
        pipeline.store_batch_summary(scene if scene is not None else bpy.context.scene,
                                     self.summary_dict)
        return self.summary_dict

    def run_blocking(self, progress, scene=None) -> dict:
        """The whole batch on this thread (scripts, --background), each result inserted as
        its object finishes; a cancel through ``progress`` keeps those. Returns the summary."""
        self._refuse_busy()
        cancelled = False
        try:
            pipeline.run_batch(self.items, progress, lambda *done: (self._deliver(*done),
                                                                    self.step()))
        except Cancelled:
            cancelled = True
        cancelled = pipeline.mark_unfinished(self.items) > 0 and cancelled
        self._blocking_result = self._summarise(scene, cancelled)
        return self._blocking_result

    @property
    def summary(self) -> str:
        return self.summary_dict["headline"] if self.summary_dict else ""

    @property
    def warning(self) -> str:
        return ""


def batch_reconstruction(objs, settings, hide_older: bool = True, prepare=None) -> BatchTask:
    """Reconstruct each of ``objs`` with its own copy of ``settings`` (``prepare(obj,
    settings)`` may adjust it): numpy copies are taken now, on the main thread."""
    return BatchTask(pipeline.batch_items(objs, settings, prepare=prepare,
                                          hide_older=hide_older))


def evaluation(obj, reference, label: str, samples=EVALUATION.samples,
               tau_rel=EVALUATION.tau_rel, emd_samples=EVALUATION.emd_samples,
               world: bool = True) -> BackgroundTask:
    """Score ``obj`` against ``reference``; metrics and error colours are written at finish."""
    from . import evaluate

    inputs = evaluate.evaluation_inputs(obj, reference, world)
    name = obj.name

    def work(progress):
        return evaluate.run_evaluation(inputs, samples=samples, tau_rel=tau_rel,
                                       emd_samples=emd_samples, progress=progress)

    def finish(output):
        target = bpy.data.objects.get(name)
        if target is None:
            raise SDFReconError(f"'{name}' was deleted while it was being evaluated.")
        evaluate.apply_evaluation(target, output, label)
        evaluate.show_error_colors(bpy.context)
        return target

    def describe(output):
        m = output["metrics"]
        return (f"Chamfer-L1 {100 * m['chamfer_l1_rel']:.3f}% of diagonal, normal consistency "
                f"{m['normal_consistency']:.3f}, F-score {m['fscore']:.3f}")

    return BackgroundTask(name, "evaluate", work, finish, describe)


def normals(obj, mode: str, neighbors: int = 8) -> BackgroundTask:
    """Estimate (``mode='estimate'``) or repair (``'repair'``) a point object's normals; the
    ``normal`` attribute is written at finish."""
    from ..core.cloud import normals as normals_mod
    from . import objects

    name, pts, given = pipeline.normals_task_inputs(obj)
    if mode == "repair" and given is None:
        raise SDFReconError(f"'{name}' has no normals to repair; use Estimate Normals.")

    def work(progress):
        progress.set_phases({"normals": 1.0})
        return normals_mod.prepare_normals(pts, given, mode, neighbors, progress)

    def finish(output):
        target = bpy.data.objects.get(name)
        if target is None:
            raise SDFReconError(f"'{name}' was deleted while its normals were computed.")
        objects.set_normals(target, output[0])
        target["sdf_recon_normals"] = str(output[1])
        return target

    def describe(output):
        report = output[1]
        if report["mode"] == "repair":
            return (f"{100 * report['inconsistent_before']:.1f}% of neighbouring normals "
                    f"disagreed; flipped {report['flipped']:,} of {len(pts):,} normals")
        return f"estimated and oriented normals for {len(pts):,} points"

    return BackgroundTask(name, mode, work, finish, describe)


def remesh(obj, resolution: int, adaptive: bool = True, device: str = "cpu",
           max_memory_gb: float = 8.0) -> BackgroundTask:
    """Re-extract a neural result from its saved decoder; the mesh is swapped in at finish."""
    record = pipeline.result_record(obj)
    if not record or not record.get("model_path"):
        raise SDFReconError(f"'{obj.name if obj else None}' has no saved decoder to re-mesh "
                            "(only Neural results that were saved can be re-meshed).")
    name, path = obj.name, record["model_path"]
    padding = record.get("settings", {}).get("padding")

    def work(progress):
        return core.remesh(path, resolution=resolution, padding=padding, adaptive=adaptive,
                           device=device, max_memory_gb=max_memory_gb, progress=progress)

    def finish(result):
        target = bpy.data.objects.get(name)
        if target is None:
            raise SDFReconError(f"'{name}' was deleted while it was being re-meshed.")
        pipeline.apply_remesh(target, result, resolution)
        return target

    return BackgroundTask(name, "re-mesh", work, finish)
