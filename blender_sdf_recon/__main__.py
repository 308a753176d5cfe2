"""``python -m blender_sdf_recon``: see :mod:`blender_sdf_recon.cli`."""

import sys


def _keep_freed_memory() -> None:
    """Let glibc's malloc keep freed memory for reuse in this process (the command line only:
    Blender's own process is left as it is).

    By default glibc hands a freed block above its mmap threshold back to the kernel, and
    trims the heap's free top above twice that threshold; the next allocation of the same
    size then faults its pages in again. The sparse Poisson solver allocates and frees a few
    1-2 MB temporaries per block, thousands of blocks in two threads: on a dense scan those
    page faults were a large share of the run's system time. Keeping the memory costs a
    slightly higher peak; both are measured in docs/benchmarks.md (*Dense scans*).
    """
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return
    m_trim_threshold, m_mmap_threshold, m_top_pad = -1, -3, -2
    mallopt(m_mmap_threshold, 256 << 20)
    mallopt(m_trim_threshold, 2 << 30)
    mallopt(m_top_pad, 64 << 20)


_keep_freed_memory()


def _no_huge_page_advice() -> None:
    """Ask numpy not to advise the kernel to back its large arrays with huge pages (the command
    line only; a value the user set is kept).

    numpy marks every array of 4 MB or more with ``madvise(MADV_HUGEPAGE)``; where transparent
    huge pages are on "madvise" with "madvise" defrag (common Linux defaults), each such
    allocation may stall in direct compaction. On a dense scan the stalls made the whole run,
    and its cleaning and mesh welding most of all, markedly slower (``/usr/bin/time`` with and
    without the advice: docs/benchmarks.md, *Dense scans*, "What paid for it").
    numpy reads the variable when it is imported, which is below.
    """
    import os

    os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")


_no_huge_page_advice()


def _stop_while_starting() -> None:
    """SIGTERM or SIGHUP before the command line has set up its own handling (while numpy and
    the package load): nothing was written yet, so one line and the signal's exit code."""
    import signal

    def stop(signum, frame):
        try:
            print(f"error: terminated by {signal.Signals(signum).name} while starting; nothing "
                  "was written", file=sys.stderr, flush=True)
        except OSError:
            pass
        raise SystemExit(128 + signum)

    for name in ("SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), stop)


_stop_while_starting()

from .cli import main  # noqa: E402

_code = main()
if _code > 128:
    # stopped by a signal (or Ctrl-C) in the middle of the work: a helper thread may still be
    # inside numpy or scipy (progress.cancellable), and finalising the interpreter under it can
    # crash (a segmentation fault instead of the exit code). Outputs and temporaries were
    # already dealt with, so leave at once.
    sys.stdout.flush()
    sys.stderr.flush()
    import os

    os._exit(_code)
raise SystemExit(_code)
