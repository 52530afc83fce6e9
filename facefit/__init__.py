"""The ``facefit`` command line: one front door to the engine, the API server, the worker and a client of the
service (``facefit fit --server URL``, :mod:`facefit.client`)."""
