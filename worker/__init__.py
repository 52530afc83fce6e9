"""The RQ adapter: the job function that runs ``engine.fit`` (:mod:`worker.tasks`), the per-process
model cache (:mod:`worker.models`) and the worker process itself (:mod:`worker.runner`).

Nothing here is imported by the API; the API names the job function by its dotted path.
"""
