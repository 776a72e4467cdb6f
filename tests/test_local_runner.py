"""Beam's local runner sends stage inputs whole: no chunk is lost to its timed flush."""
import time

import pytest
import tensorflow_datasets as tfds
from apache_beam.runners.portability.fn_api_runner import worker_handlers
from apache_beam.runners.worker import data_plane

from lens_tfds import local_runner
from lens_tfds.substructure import substructure_dataset_builder as sdb


def bytes_delivered(n_chunks=100, chunk=100_000):
    """Write chunks the way the runner feeds a worker, through a send queue that stalls for
    50 ms per hand-over; return (bytes that reached the queue, bytes written)."""
    sent = []

    def stalling_send(data):
        time.sleep(0.05)
        sent.append(len(data))

    stream = data_plane.ClosableOutputStream.create(
        lambda data: sent.append(len(data)), stalling_send, worker_handlers.DATA_BUFFER_TIME_LIMIT_MS)
    for _ in range(n_chunks):
        stream.write(b"x" * chunk)
        time.sleep(0.015)  # 1.5 s of writing: the runner's 1 s timed flush fires inside it
    stream.close()
    return sum(sent), n_chunks * chunk


def test_every_byte_written_reaches_the_send_queue():
    before = worker_handlers.DATA_BUFFER_TIME_LIMIT_MS
    with local_runner.size_flushed_data_plane():
        delivered, written = bytes_delivered()
    assert delivered == written
    assert worker_handlers.DATA_BUFFER_TIME_LIMIT_MS == before


@pytest.mark.parametrize("use_beam", [True, False])
def test_the_builder_runs_its_beam_pipelines_inside_the_context(tmp_path, monkeypatch, use_beam):
    from apache_beam.options.pipeline_options import PipelineOptions
    seen = []

    class Ran(Exception):
        pass

    def record(self, dl_manager, download_config):
        seen.append(worker_handlers.DATA_BUFFER_TIME_LIMIT_MS)
        raise Ran

    monkeypatch.setattr(tfds.core.GeneratorBasedBuilder, "_download_and_prepare", record)
    before = worker_handlers.DATA_BUFFER_TIME_LIMIT_MS
    config = tfds.download.DownloadConfig(
        beam_options=PipelineOptions(runner="FnApiRunner") if use_beam else None)
    with pytest.raises(Ran):
        sdb.Builder(config="single_p01", data_dir=str(tmp_path)).download_and_prepare(download_config=config)
    assert seen == [0 if use_beam else before]
    assert worker_handlers.DATA_BUFFER_TIME_LIMIT_MS == before
