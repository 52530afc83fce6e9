"""The ``facefit`` command line: one front door to the engine, the API server and the worker."""
