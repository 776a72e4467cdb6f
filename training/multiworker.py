"""lens-fit on several machines: `tf.distribute.MultiWorkerMirroredStrategy`, set up by TF_CONFIG.

Keras 3 `fit` does not run under this strategy (keras-team/keras#20585), so this is a custom
training loop with the effects of the `fit` path: the same schedule, class-weighted loss, data
and callbacks (metrics.csv, TensorBoard, best model), and resume after a kill.

- Every worker runs the same `lens-fit` command with its own TF_CONFIG, the standard
  `{"cluster": {"worker": ["host:port", ...]}, "task": {"type": "worker", "index": i}}`.
- Each worker reads its own share of the TFDS files (`data.get_dataset(input_context=...)`) and
  takes the same number of full batches an epoch; gradients are summed over all replicas.
- Only the chief (worker 0, or the "chief" task) writes OUT. OUT must be one folder that every
  worker can read (a shared file system, or gs://), because a restarted cluster resumes from the
  chief's checkpoint in OUT/backup after the last finished epoch.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile

from lens_common.cli import UsageError
from training.fit_run import (BACKUP_DIR, METRICS_FILE, MODEL_FILE, check_inputs, compile_model,
                              finish_run, make_callbacks, prepare_run_folder, sample_images,
                              train_split, training_class_weights, training_data_version)


def cluster_from_env() -> dict | None:
    """Returns TF_CONFIG parsed ({"cluster": ..., "task": ...}), or None when it is not set.

    Raises UsageError when it is not JSON or lacks a worker list and this process's task.
    """
    text = os.environ.get("TF_CONFIG", "").strip()
    if not text:
        return None
    try:
        config = json.loads(text)
        cluster, task = config["cluster"], config["task"]
        hosts = cluster[task["type"]]
        if not (isinstance(cluster.get("worker", []), list)
                and 0 <= int(task["index"]) < len(hosts)):
            raise ValueError("task index out of range")
    except (ValueError, KeyError, TypeError) as err:
        raise UsageError(f"TF_CONFIG is not a usable cluster spec ({err}); expected "
                         '{"cluster": {"worker": ["host:port", ...]}, "task": '
                         '{"type": "worker", "index": i}}') from None
    return config


def local_cluster(num_workers: int) -> list[str]:
    """Returns one TF_CONFIG (JSON text) per worker of a cluster on 127.0.0.1, on free ports."""
    import socket

    ports = []
    for _ in range(num_workers):
        with socket.socket() as s:  # the OS picks a free port; the worker binds it soon after
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    hosts = [f"127.0.0.1:{p}" for p in ports]
    return [json.dumps({"cluster": {"worker": hosts}, "task": {"type": "worker", "index": i}})
            for i in range(num_workers)]


def is_chief(config: dict) -> bool:
    """True for the task that writes: the "chief" task, else worker 0 when there is none."""
    task = config["task"]
    if "chief" in config["cluster"]:
        return task["type"] == "chief"
    return task["type"] == "worker" and int(task["index"]) == 0


def train(args, config: dict, extra_callbacks=()) -> dict:
    """Runs (or resumes) this worker's part of a multi-worker run; returns run.json's contents
    (on the chief; other workers return {"status": "finished"})."""
    import tensorflow as tf

    # Rings of gRPC collectives: the implementation that needs no NCCL (CPU-only clusters).
    strategy = tf.distribute.MultiWorkerMirroredStrategy(
        communication_options=tf.distribute.experimental.CommunicationOptions(
            implementation=tf.distribute.experimental.CommunicationImplementation.RING))
    workers = strategy.extended._num_workers  # the chief counts as a worker
    replicas = strategy.num_replicas_in_sync
    chief = is_chief(config)
    print(f"workers: {workers}, replicas: {replicas}", flush=True)

    import keras
    from training.callbacks import read_metrics

    check_inputs(args)
    if args.stream:  # each worker would need its own seed range: not built yet
        raise UsageError("--stream does not run under TF_CONFIG yet; stream on one machine")
    if args.xla:
        raise UsageError("--xla is for one machine; the TF_CONFIG loop runs without XLA")
    import models

    if models.target(args.model) != "label":
        raise UsageError(f"--model {args.model} trains on one machine; the TF_CONFIG loop takes binary labels")
    split = train_split(args)
    weights = training_class_weights(args)  # of what is trained on: the split kept by the cut
    state = {"status": "running"}
    if chief:
        state, _ = prepare_run_folder(args, "multiworker", training_data_version(args))
    if state.get("status") == "finished":
        print(f"{args.out}: this run has already finished; best model in {MODEL_FILE}")
        return state

    keras.utils.set_random_seed(args.seed)
    global_batch = args.batch_size * replicas
    print(f"global batch: {global_batch}; class weights: {weights}", flush=True)
    steps = steps_per_epoch(args, workers, split, global_batch)
    train_ds, val_ds = distributed_datasets(args, strategy, workers, split, global_batch, steps)

    with strategy.scope():
        model = compile_model(args.model, args.learning_rate, init_model=args.init_model)
        model.optimizer.build(model.trainable_variables)
        epoch_var = tf.Variable(0, dtype=tf.int64, trainable=False, name="epoch")
    checkpoint = tf.train.Checkpoint(model=model, optimizer=model.optimizer, epoch=epoch_var)
    backup = os.path.join(args.out, BACKUP_DIR)
    latest = tf.train.latest_checkpoint(backup)
    if latest:
        checkpoint.restore(latest).assert_existing_objects_matched()
    resume_epoch = int(epoch_var.numpy())
    total_epochs = args.epochs + args.fine_tune_epochs
    if resume_epoch:
        print(f"resuming at epoch {resume_epoch} of {total_epochs}", flush=True)
    history = read_metrics(os.path.join(args.out, METRICS_FILE))
    callbacks = keras.callbacks.CallbackList(
        make_callbacks(args, args.out, resume_epoch, history, sample_images(args) if chief else {},
                       chief=chief) + list(extra_callbacks),
        model=model)

    train_step, val_step = make_steps(model, strategy, weights)
    model.stop_training = False
    callbacks.on_train_begin()
    for epoch in range(resume_epoch, total_epochs):
        callbacks.on_epoch_begin(epoch)
        logs = run_epoch(train_step, train_ds, ("loss", "accuracy"))
        # Keras fit makes one more iterator at the end of an epoch of known size, and another at
        # the next epoch's start (keras/src/trainers/epoch_iterator.py); each draws a new
        # shuffle. Doing the same gives one worker fit's data order, epoch after epoch.
        iter(train_ds)
        logs.update(run_epoch(val_step, val_ds, ("val_loss", "val_accuracy")))
        print(f"epoch {epoch + 1}/{total_epochs}: " + ", ".join(f"{k} {v:.4f}" for k, v in logs.items()),
              flush=True)
        callbacks.on_epoch_end(epoch, logs)
        epoch_var.assign(epoch + 1)
        save_backup(checkpoint, backup, chief)  # after the writers: a kill between redoes the epoch
        if model.stop_training:
            break
    callbacks.on_train_end()
    if not chief:
        return {"status": "finished"}
    shutil.rmtree(backup, ignore_errors=True)  # finished: run.json now says so (as fit does)
    return finish_run(args, state, workers=workers, replicas=replicas, global_batch=global_batch,
                      steps_per_epoch=steps, class_weights={str(k): v for k, v in weights.items()})


def steps_per_epoch(args, workers: int, split: str, global_batch: int) -> int:
    """Returns the training steps of an epoch: one pass on one worker (the last batch partial,
    as `fit` does); on several, the full global batches that the smallest share fills. The
    shares count only the examples kept by --min_train_m_high."""
    from training import data

    sizes = data.shard_sizes(args.config, args.data_dir, split, workers, args.min_train_m_high)
    if workers == 1:
        return math.ceil(sizes[0] / global_batch)
    steps = min(sizes) * workers // global_batch
    if steps == 0:
        raise UsageError(f"{split} has too few examples for {workers} workers at a global batch "
                         f"of {global_batch} (shares {sizes})")
    return steps


def distributed_datasets(args, strategy, workers: int, split: str, global_batch: int, steps: int):
    """Returns (training, validation) distributed datasets: each worker reads its own share."""
    from training import data

    several = workers > 1
    cache = not args.no_cache

    def training(context):
        batch = context.get_per_replica_batch_size(global_batch)
        replicas_here = context.num_replicas_in_sync // context.num_input_pipelines
        return data.get_dataset(args.config, args.data_dir, split, batch, True, args.seed,
                                cache=cache, augmentation=args.augment, input_context=context,
                                num_batches=steps * replicas_here if several else None,
                                min_m_high=args.min_train_m_high)

    def validation(context):
        batch = context.get_per_replica_batch_size(global_batch)
        return data.get_dataset(args.config, args.data_dir, "validation", batch, False,
                                cache=cache, input_context=context)

    return (strategy.distribute_datasets_from_function(training),
            strategy.distribute_datasets_from_function(validation))


def make_steps(model, strategy, weights: dict):
    """Returns (train_step, val_step): tf.functions of a distributed batch that return the
    batch's sums over all replicas, (weighted loss, examples, weighted correct, weight); in
    validation every weight is 1. The training loss is the class-weighted NLL summed
    over the global batch and divided by its size, as Keras `fit` with `class_weight` has it."""
    import keras
    import tensorflow as tf

    nll = keras.losses.SparseCategoricalCrossentropy(reduction=None)
    table = tf.constant([weights[c] for c in sorted(weights)], tf.float32)
    optimizer = model.optimizer
    sum_ = tf.distribute.ReduceOp.SUM

    def train_replica(images, labels):
        w = tf.gather(table, labels)
        n = tf.distribute.get_replica_context().all_reduce(sum_, tf.cast(tf.size(labels), tf.float32))
        with tf.GradientTape() as tape:
            probs = model(images, training=True)
            per_example = nll(labels, probs)
            loss = tf.reduce_sum(w * per_example) / n
        grads = tape.gradient(loss, model.trainable_variables)
        optimizer.apply_gradients(zip(grads, model.trainable_variables))
        correct = tf.cast(tf.equal(tf.argmax(probs, -1), labels), tf.float32)
        # Keras weights the training accuracy by the class weights too.
        return tf.stack([tf.reduce_sum(w * per_example), tf.cast(tf.size(labels), tf.float32),
                         tf.reduce_sum(w * correct), tf.reduce_sum(w)])

    def val_replica(images, labels):
        probs = model(images, training=False)
        ones = tf.ones_like(labels, tf.float32)
        correct = tf.cast(tf.equal(tf.argmax(probs, -1), labels), tf.float32)
        per_example = nll(labels, probs)
        return tf.stack([tf.reduce_sum(per_example), tf.reduce_sum(ones), tf.reduce_sum(correct),
                         tf.reduce_sum(ones)])

    def distributed(replica_fn):
        @tf.function
        def step(batch):
            per_replica = strategy.run(replica_fn, args=batch)
            return strategy.reduce(sum_, per_replica, axis=None)
        return step

    return distributed(train_replica), distributed(val_replica)


def run_epoch(step, dataset, names: tuple[str, str]) -> dict:
    """Runs `step` over one pass of the distributed `dataset`; returns {names[0]: mean loss
    (loss sum / examples), names[1]: accuracy (weighted correct / weight)}."""
    import numpy as np

    total = np.zeros(4)
    for batch in dataset:
        total += step(batch).numpy()
    return {names[0]: float(total[0] / total[1]), names[1]: float(total[2] / total[3])}


def save_backup(checkpoint, backup: str, chief: bool) -> None:
    """Writes the resume state: the chief into OUT/backup (keeping the last two), every other
    worker into a temporary folder that is then removed (all workers take part in a save)."""
    import tensorflow as tf

    folder = backup if chief else tempfile.mkdtemp(prefix="lens-fit-worker-")
    tf.train.CheckpointManager(checkpoint, folder, max_to_keep=2).save()
    if not chief:
        shutil.rmtree(folder, ignore_errors=True)
