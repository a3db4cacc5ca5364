"""Several processes, one database (SPEC §11): the grading queue and its workers, rate limits
and values shared through the database, the live panel of every process.

* ``models.py`` — the shared tables (migration 0004).
* ``jobs.py`` — enqueue, claim (``FOR UPDATE SKIP LOCKED``), finish, retry a dead worker's job.
* ``backend.py`` — ``--grading queue`` in the serving process: store, enqueue, wait.
* ``worker.py`` — ``lecture grade-worker``: take jobs, grade them in a warm zygote.
* ``shared.py`` — what a multi-process server shares: limits, join code, instructor token,
  live sessions, regrade progress; ``setup(app)`` wires it at start-up.
"""
