"""FastAPI dependencies: what a route handler needs, taken from the application it runs in.

``create_app`` puts one of each on ``app.state``; handlers declare them as parameters
(``jobs: JobQueue = Depends(get_jobs)``), so a test or a second app with other settings gets its
own without any module-level state. They are ``async def`` because FastAPI runs a plain ``def``
dependency in a worker thread: each would cost a thread hand-off (two wake-ups) per request.
"""

from __future__ import annotations

import threading

import redis
from fastapi import Depends, Request, Security
from fastapi.security import HTTPAuthorizationCredentials

from .auth import KeyRing, Principal, bearer_scheme
from .jobs import JobQueue
from .models import ModelCatalogue
from .settings import Settings
from .store import ResultStore


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_redis(request: Request) -> redis.Redis:
    return request.app.state.redis


async def get_store(request: Request) -> ResultStore:
    return request.app.state.store


async def get_jobs(request: Request) -> JobQueue:
    return request.app.state.jobs


async def get_catalogue(request: Request) -> ModelCatalogue:
    return request.app.state.catalogue


async def get_decode_slots(request: Request) -> threading.BoundedSemaphore:
    return request.app.state.decode_slots


async def get_keyring(request: Request) -> KeyRing:
    return request.app.state.keyring


async def get_principal(credentials: HTTPAuthorizationCredentials | None = Security(bearer_scheme),
                  keys: KeyRing = Depends(get_keyring)) -> Principal:
    """The caller: anonymous without configured keys, else the key's owner, else a 401 problem."""
    return keys.principal(credentials)
