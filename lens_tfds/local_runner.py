"""Beam's local runner (FnApiRunner) without the race that loses examples.

Why: the FnApiRunner sends each stage's input to its workers through a data-plane stream
(`apache_beam.runners.worker.data_plane`) that a background thread also flushes every
`worker_handlers.DATA_BUFFER_TIME_LIMIT_MS` (1000 ms). That flush takes the buffer, hands it
to the send queue, and only then clears it, while the runner's thread goes on writing chunks:
a chunk written while the hand-over waits is cleared unsent, without an error. In TFDS's
default writer the stage that assigns shards reads a materialised split in 10 MB chunks, so
whole chunks of examples vanish (measured on apache-beam 2.78 with 2 workers: 7,000 - 13,000
of 80,000 30-kB elements, and 0 - 3,248 of 40,000; a full nsub_p01 build wrote 55,935 of its
80,000 training examples). The same timed flush also failed one-worker builds of a full
config: it handed on the 2.4 GB training split in one piece, and Beam refuses a flush past
2 GB. With size-based flushing only (Beam's own default on the SDK side) the runner writes a
stage's input whole and sends it when it closes the stream, as it already did whenever the
writes ended within the first second.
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
