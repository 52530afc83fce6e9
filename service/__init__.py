"""facefit's HTTP API (FastAPI). ``service.app.create_app`` builds it; ``facefit serve`` runs it.

Light on purpose: importing :mod:`service` (as the workers do, for the settings, the job layer
and the result store) does not import FastAPI.
"""
