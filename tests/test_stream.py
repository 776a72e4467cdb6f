"""training.stream: seeds, order, augmentation, determinism, resume and the worker processes.

The tests marked slow start worker pools (the first one imports the simulator in the fork server,
tens of seconds on a busy machine); the others need no workers.
"""
import gc
import itertools
import multiprocessing
import os
import signal
import subprocess
import sys
import time

import numpy as np
import psutil
import pytest

from training import stream
from training.data import DataError, weights_from_counts

CONFIG = "nsub_p01"
N, B = 8, 4  # examples per epoch, batch size: two batches an epoch
CUT = 3e9  # M_sun, inside the upper m_high half: the seed's m_high decides, not its half alone
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_seeds_follow_epochs():
    assert stream.STREAM_OFFSET % 4 == 0
    assert stream.stream_seeds(0, N) == range(stream.STREAM_OFFSET, stream.STREAM_OFFSET + N)
    assert stream.stream_seeds(1, N)[0] == stream.STREAM_OFFSET + N
    for epoch in range(5):  # epochs are back to back: a resumed run continues the same sequence
        assert stream.stream_seeds(epoch, 6)[-1] + 1 == stream.stream_seeds(epoch + 1, 6)[0]


def test_seeds_disjoint_from_stored_splits():
    from lens_tfds.config import CONFIGS
    from lens_tfds.example import SPLIT_OFFSETS, example_seed

    for config in CONFIGS.values():
        for split, size in config.split_sizes.items():
            assert SPLIT_OFFSETS[split] + size <= stream.STREAM_OFFSET, (config.name, split)
    # Whatever a split's size: indices are below 1e9.
    assert max(example_seed(split, 999_999_999) for split in SPLIT_OFFSETS) < stream.STREAM_OFFSET
    assert min(SPLIT_OFFSETS.values()) >= 0


def test_labels_balanced_over_an_epoch():
    for epoch, n in [(0, 8), (1, 8), (7, 64), (3, 1000)]:
        counts = np.bincount([s % 2 for s in stream.stream_seeds(epoch, n)], minlength=2)
        assert counts.tolist() == [n // 2, n // 2]
        assert stream.stream_class_weights() == weights_from_counts(counts) == {0: 2.0, 1: 2.0}


@pytest.mark.parametrize("kwargs", [dict(examples_per_epoch=6), dict(workers=0), dict(start_epoch=-1),
                                    dict(augmentation="mirror"), dict(config_name="nope")])
def test_bad_arguments(kwargs):
    args = dict(config_name=CONFIG, start_epoch=0, examples_per_epoch=N, batch_size=B, workers=1) | kwargs
    with pytest.raises(DataError):
        stream.stream_dataset(**args)


def test_default_workers_leave_a_core():
    assert stream.default_workers() == max(1, os.cpu_count() - 1)


# ----------------------------------------------------------------------------- --min_train_m_high

def test_without_a_cut_the_order_is_the_seed_range():
    s = stream.STREAM_OFFSET
    assert list(itertools.islice(stream.stream_order(CONFIG, 0), 20)) == list(range(s, s + 20))
    assert list(itertools.islice(stream.stream_order(CONFIG, 7), 9)) == list(range(s + 7, s + 16))
    assert stream.epoch_seeds(CONFIG, 3, N) == list(stream.stream_seeds(3, N))


def test_m_high_from_seed_is_what_the_example_stores():
    import lens_tfds
    from lens_tfds.example import m_high_from_seed

    config = lens_tfds.get_config(CONFIG)
    for seed in (stream.STREAM_OFFSET, stream.STREAM_OFFSET + 1, stream.STREAM_OFFSET + 3, 5, 1_000_000_007):
        made = lens_tfds.generate_from_seed(config, seed)["m_high"]
        assert m_high_from_seed(config, seed) == made  # exactly: the same float32
        assert (made == 0) == (seed % 2 == 0)


def test_a_cut_skips_the_light_substructure_seeds_and_keeps_batches_balanced():
    import lens_tfds
    from lens_tfds.example import m_high_from_seed

    config = lens_tfds.get_config(CONFIG)
    s, n = stream.STREAM_OFFSET, 64
    seeds = stream.epoch_seeds(CONFIG, 0, 2 * n, CUT)
    assert stream.epoch_seeds(CONFIG, 0, 2 * n, CUT) == seeds  # a pure function of (config, cut, epoch)
    # A run resumed at epoch 1 trains on what epoch 1 of the uninterrupted run was.
    assert stream.epoch_seeds(CONFIG, 0, n, CUT) + stream.epoch_seeds(CONFIG, 1, n, CUT) == seeds
    assert seeds[0::2] == list(range(s, s + 2 * n, 2))  # every macro-only seed, in its place
    kept = seeds[1::2]
    assert kept == sorted(kept) and all(seed % 2 == 1 for seed in kept)
    skipped = sorted(set(range(s + 1, kept[-1], 2)) - set(kept))
    assert len(skipped) > len(kept)  # half of them are in the lower half, below 1e9
    assert all(m_high_from_seed(config, seed) >= CUT for seed in kept)
    assert all(m_high_from_seed(config, seed) < CUT for seed in skipped)
    assert any((seed // 2) % 2 == 1 for seed in skipped)  # skipped on m_high, not on the half
    for seed in (kept[0], skipped[0], skipped[-1]):  # the examples themselves agree
        assert (lens_tfds.generate_from_seed(config, seed)["m_high"] >= CUT) == (seed in kept)
    for b in range(0, 2 * n, B):  # B/2 of each class in every batch: the weights stay {0: 2, 1: 2}
        assert sorted(seed % 2 for seed in seeds[b:b + B]) == [0, 0, 1, 1]
    with pytest.raises(DataError, match="leaves no substructure example of nsub_p01 to stream"):
        stream.stream_dataset(CONFIG, 0, N, B, workers=1, min_m_high=1e11)


# ----------------------------------------------------------------------------- with workers

@pytest.fixture(scope="module")
def expected():
    """{seed: image (79, 79, 1)} of the first 3 batches' seeds, made in this process."""
    import lens_tfds

    config = lens_tfds.get_config(CONFIG)
    return {s: lens_tfds.generate_from_seed(config, s)["image"] for s in range(stream.STREAM_OFFSET,
                                                                               stream.STREAM_OFFSET + 3 * B)}


def take(num_batches, **kwargs):
    """The first batches of a stream as numpy, and the pids of the workers that made them."""
    args = dict(config_name=CONFIG, start_epoch=0, examples_per_epoch=N, batch_size=B, workers=2, seed=3)
    it = iter(stream.stream_dataset(**(args | kwargs)))
    batches = [tuple(t.numpy() for t in next(it)) for _ in range(num_batches)]
    pids = [p.pid for p in multiprocessing.active_children()]
    del it
    return batches, pids


def symmetries(image):
    return [np.rot90(im, k, axes=(0, 1)) for im in (image, image[:, ::-1]) for k in range(4)]


def match(batch, expected, first_seed, augmented):
    """The seeds, in batch order, whose expected image each image of the batch is (up to the 8
    symmetries if augmented); asserts that they are exactly the batch's seeds."""
    images, labels = batch
    assert images.shape == (B, 79, 79, 1) and images.dtype == np.float32 and labels.dtype == np.int64
    seeds = []
    for image in images:
        found = [s for s in range(first_seed, first_seed + B)
                 if any(np.array_equal(image, v) for v in (symmetries(expected[s]) if augmented else [expected[s]]))]
        assert len(found) == 1
        seeds += found
    assert sorted(seeds) == list(range(first_seed, first_seed + B))
    assert labels.tolist() == [s % 2 for s in seeds]
    return seeds


def state(pid):
    """(status, parent pid) of a process, None if there is none."""
    try:
        process = psutil.Process(pid)
        return process.status(), process.ppid()
    except psutil.NoSuchProcess:
        return None


def wait_gone(pids, timeout=30.0):
    """Asserts that within `timeout` seconds none of the processes runs or is a zombie of ours."""
    deadline = time.monotonic() + timeout
    while True:
        multiprocessing.active_children()  # reaps this process's finished children
        states = {p: state(p) for p in pids}
        left = {p: s for p, s in states.items()
                if s is not None and (s[0] != psutil.STATUS_ZOMBIE or s[1] == os.getpid())}
        if not left:
            return
        assert time.monotonic() < deadline, f"still there (status, parent): {left}"
        time.sleep(0.2)


@pytest.mark.slow
def test_batches_hold_the_seeds_in_order(expected):
    batches, pids = take(3, augmentation="none")  # 3 batches: into the second epoch
    seeds = [match(batch, expected, stream.STREAM_OFFSET + b * B, augmented=False) for b, batch in enumerate(batches)]
    assert len(pids) == 2
    gc.collect()
    wait_gone(pids)  # the pool ends with its iterator
    assert not multiprocessing.active_children()
    assert sum(s % 2 for s in sum(seeds, [])) == 3 * B // 2


@pytest.mark.slow
def test_augmented_deterministic_and_resumable(expected):
    run, _ = take(3)
    for b, batch in enumerate(run):
        match(batch, expected, stream.STREAM_OFFSET + b * B, augmented=True)
    again, _ = take(1, workers=1)  # the same arguments but the parallelism: the same batch
    np.testing.assert_array_equal(again[0][0], run[0][0])
    np.testing.assert_array_equal(again[0][1], run[0][1])
    resumed, _ = take(1, start_epoch=1)  # a run resumed at epoch 1 trains on what epoch 1 was
    assert match(resumed[0], expected, stream.STREAM_OFFSET + N, augmented=True)
    np.testing.assert_array_equal(resumed[0][0], run[2][0])
    np.testing.assert_array_equal(resumed[0][1], run[2][1])
    other, _ = take(1, seed=4)  # another seed: the same examples, transformed otherwise
    match(other[0], expected, stream.STREAM_OFFSET, augmented=True)
    assert not np.array_equal(other[0][0], run[0][0])
    gc.collect()


@pytest.mark.slow
def test_a_cut_stream_yields_the_kept_seeds_examples_and_resumes_exactly():
    import lens_tfds

    config = lens_tfds.get_config(CONFIG)
    seeds = stream.epoch_seeds(CONFIG, 0, 2 * N, CUT)[:3 * B]
    made = {seed: lens_tfds.generate_from_seed(config, seed) for seed in seeds}
    run, _ = take(3, min_m_high=CUT, augmentation="none")
    for b, (images, labels) in enumerate(run):  # batch b: seeds b * B ... in a per-batch order
        order = [next(s for s in seeds[b * B:(b + 1) * B] if np.array_equal(image, made[s]["image"]))
                 for image in images]
        assert sorted(order) == sorted(seeds[b * B:(b + 1) * B])
        assert labels.tolist() == [s % 2 for s in order]
        assert all(made[s]["m_high"] >= CUT for s in order if s % 2)
    resumed, _ = take(1, start_epoch=1, min_m_high=CUT, augmentation="none", workers=1)
    np.testing.assert_array_equal(resumed[0][0], run[2][0])  # epoch 1's first batch
    np.testing.assert_array_equal(resumed[0][1], run[2][1])
    gc.collect()


@pytest.mark.slow
def test_a_seed_lost_with_its_worker_is_made_again(expected, monkeypatch, capfd):
    """A Pool replaces a dead worker but not its task: the stream must make that seed again."""
    import multiprocessing.pool

    monkeypatch.setattr(stream, "STALL_S", 1.0)
    examples = stream._examples(CONFIG, itertools.count(stream.STREAM_OFFSET), 1)
    got = [next(examples)]
    frame = examples.gi_frame.f_locals
    lost, _ = frame["pending"][0]
    # What a task lost with its worker looks like: a result that never arrives.
    frame["pending"][0] = (lost, multiprocessing.pool.ApplyResult(frame["pool"], None, None))
    got += [next(examples) for _ in range(3)]
    examples.close()
    for offset, (image, label) in enumerate(got):
        seed = stream.STREAM_OFFSET + offset
        np.testing.assert_array_equal(image, expected[seed])
        assert label == seed % 2
    assert lost == stream.STREAM_OFFSET + 1
    assert f"stream: seed {lost} not made in 1 s (a worker died?); making it again" in capfd.readouterr().err


EXITING = f"""
import multiprocessing
from training import stream
it = iter(stream.stream_dataset({CONFIG!r}, 0, {N}, {B}, workers=1, augmentation="none"))
next(it)
print(*[p.pid for p in multiprocessing.active_children()], flush=True)
"""  # and exits with the iterator alive, its generator waiting for the pool


@pytest.mark.slow
def test_process_exits_with_a_live_stream():
    proc = subprocess.Popen([sys.executable, "-c", EXITING], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        out, _ = proc.communicate(timeout=240)
    finally:
        proc.kill()
        proc.wait()
    pids = [int(p) for p in out.split()]
    assert proc.returncode == 0 and len(pids) == 1
    wait_gone(pids)


KILLED_PARENT = f"""
import itertools, multiprocessing, time
from training import stream
examples = stream._examples({CONFIG!r}, itertools.count(stream.STREAM_OFFSET), 2)
next(examples)
while not all(r.ready() for _, r in examples.gi_frame.f_locals["pending"]):  # then the workers idle
    time.sleep(0.1)
print(*[p.pid for p in multiprocessing.active_children()], flush=True)
time.sleep(600)
"""


@pytest.mark.slow
def test_workers_exit_when_the_parent_is_killed():
    # stderr: the orphaned workers' broken pipes and the semaphores that nobody cleaned up.
    proc = subprocess.Popen([sys.executable, "-c", KILLED_PARENT], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert len(pids) == 2 and all(psutil.pid_exists(p) for p in pids)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    wait_gone(pids)
