"""The API's routes: ``fits`` (submit, status, cancel, erase, results), ``meta`` (models, info, health), ``page`` (``/``, ``/docs``)."""
