"""Training-jobs domain: the job records, their dispatch (procrastinate on PostgreSQL, an
in-process queue otherwise), the runners and the HTTP routes.

Modules:

* ``models`` – the ``training_jobs`` table (ORM).
* ``schemas`` – request/response models, the hyper-parameter model mirroring TrainConfig.
* ``service`` – the router's side: submit, get, list, cancel, count (keyword-only functions).
* ``queue`` – the in-process queue: claim, heartbeat, release, recover jobs of dead owners.
* ``fenced`` – the training child's writes (progress, cancel flag, final state), token-fenced.
* ``policy`` – the restart policy (requeue once, then fail; cancelled when asked).
* ``records`` – JSON-safe values, clipped reasons, the backend test.
* ``runner`` – what a spawned child process runs: one job, from dataset to registered version.
* ``runtime`` – ``JobRuntime``: the claim loop that spawns and supervises child processes.
* ``engine`` – the task engine on PostgreSQL (procrastinate): defer, abort, the ``hpinn.train``
  task that claims its job row and supervises the child, the periodic stalled sweep and prune.
* ``worker`` – ``run_worker(settings)``: ``hpinn worker``, procrastinate's worker on PostgreSQL
  or the in-process loop as a stand-alone process.
* ``router`` – the ``/v1/training-jobs`` routes.
"""
