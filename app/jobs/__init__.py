"""Training-jobs domain: the database-backed job queue, the runners and the HTTP routes.

Modules:

* ``models`` – the ``training_jobs`` table (ORM).
* ``schemas`` – request/response models, the hyper-parameter model mirroring TrainConfig.
* ``service`` – keyword-only functions: submit, get, list, cancel, claim, heartbeat, recover.
* ``runner`` – what a spawned child process runs: one job, from dataset to registered version.
* ``runtime`` – ``JobRuntime``: the claim loop that spawns and supervises child processes.
* ``worker`` – ``run_worker(settings)``: the same loop as a stand-alone process.
* ``router`` – the ``/v1/training-jobs`` routes.
"""
