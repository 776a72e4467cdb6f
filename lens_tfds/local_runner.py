"""Beam's local runner (FnApiRunner) with its data plane flushed by size only.

Its timed flush (every `worker_handlers.DATA_BUFFER_TIME_LIMIT_MS`) can clear chunks that were
never sent, losing examples without an error; the builder runs Beam pipelines inside
`size_flushed_data_plane`. The story and the measurements: docs/BENCHMARKS.md, "Beam's local runner".
"""
from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def size_flushed_data_plane() -> Iterator[None]:
    """Within this context, pipelines run by Beam's local runner flush data by size only.

    The runner reads `DATA_BUFFER_TIME_LIMIT_MS` when a pipeline starts its workers, so the
    pipeline must run inside the context. Other runners are not affected. Restores the
    previous value on exit.
    """
    from apache_beam.runners.portability.fn_api_runner import worker_handlers

    saved = worker_handlers.DATA_BUFFER_TIME_LIMIT_MS
    worker_handlers.DATA_BUFFER_TIME_LIMIT_MS = 0
    try:
        yield
    finally:
        worker_handlers.DATA_BUFFER_TIME_LIMIT_MS = saved
