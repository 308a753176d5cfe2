"""``python -m blender_sdf_recon``: see :mod:`blender_sdf_recon.cli`."""

import sys


def _keep_freed_memory() -> None:
    """Let glibc's malloc keep freed memory for reuse in this process (the command line only:
    Blender's own process is left as it is).

    By default glibc hands a freed block above its mmap threshold back to the kernel, and
    trims the heap's free top above twice that threshold; the next allocation of the same
    size then faults its pages in again. The sparse Poisson solver allocates and frees a few
    1-2 MB temporaries per block, thousands of blocks in two threads: on 1 M points that was
    8-10 s of system time in a 28 s run. Measured with ``/usr/bin/time``: docs/benchmarks.md
    (*Dense scans*). The cost is a peak about 0.1 GB higher.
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

from .cli import main  # noqa: E402

raise SystemExit(main())
