"""Optional API keys: ``Authorization: Bearer KEY`` on every ``/v1/`` request when keys are configured.

A key is never stored, logged or echoed: the service keeps only SHA-256 digests, compares a
presented key's digest with every configured digest in constant time (``hmac.compare_digest``,
no early exit), and labels the fits a key submits with an *owner* id derived from the digest, so
a key sees only its own fits. With no keys configured there is no owner and no check.
"""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass

from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .errors import Problem

#: The OpenAPI security scheme; auto_error=False so a missing header becomes our 401 problem document.
bearer_scheme = HTTPBearer(auto_error=False, scheme_name="apiKey",
                           description="an API key, when the deployment sets FACEFIT_API_KEYS or "
                                       "FACEFIT_API_KEYS_FILE (without keys the header is ignored)")


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode("utf-8")).digest()


@dataclass(frozen=True)
class Principal:
    """Who is calling: ``owner`` labels their fits (``None`` when the service has no keys)."""

    owner: str | None

    @property
    def limited(self) -> bool:
        return self.owner is not None


ANONYMOUS = Principal(None)


class KeyRing:
    """The configured keys, as digests only."""

    def __init__(self, keys: list[str]):
        self._digests = [_digest(k) for k in keys]

    @property
    def enabled(self) -> bool:
        return bool(self._digests)

    def identify(self, presented: str) -> Principal | None:
        """The principal for ``presented``, or ``None`` when it is no configured key (constant time)."""
        digest = _digest(presented)
        match = None
        for known in self._digests:  # every digest is compared: the time does not tell which one matched
            if hmac.compare_digest(digest, known):
                match = known
        if match is None:
            return None
        return Principal(hashlib.sha256(b"facefit-owner:" + match).hexdigest()[:24])

    def principal(self, credentials: HTTPAuthorizationCredentials | None) -> Principal:
        """The caller of a ``/v1/`` request, or a 401 problem."""
        if not self.enabled:
            return ANONYMOUS
        if credentials is None or credentials.scheme.lower() != "bearer" or not credentials.credentials:
            raise _unauthorized("this service needs an API key: send 'Authorization: Bearer <your key>'")
        principal = self.identify(credentials.credentials)
        if principal is None:
            raise _unauthorized("the API key is not valid for this service; check it, or ask its operator for one")
        return principal


def _unauthorized(detail: str) -> Problem:
    return Problem(401, "unauthorized", "API key required", detail,
                   headers={"WWW-Authenticate": 'Bearer realm="facefit"'})
