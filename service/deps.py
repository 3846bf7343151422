"""Dependencies of the routes, as ``Annotated`` aliases (override them in tests)."""

from __future__ import annotations

import hashlib
import hmac
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from scanclean.service.errors import ServiceError
from scanclean.service.jobs import OPEN_OWNER, JobStore
from scanclean.service.metrics import Metrics
from scanclean.service.settings import Settings

_bearer = HTTPBearer(
    auto_error=False,
    description="API key, when the service is configured with SCANCLEAN_API_KEYS.",
)


def get_settings(request: Request) -> Settings:
    """The app's settings."""
    settings: Settings = request.app.state.settings
    return settings


def get_store(request: Request) -> JobStore:
    """The job store the lifespan opened."""
    store: JobStore = request.app.state.store
    return store


def get_metrics(request: Request) -> Metrics:
    """The app's metrics."""
    metrics: Metrics = request.app.state.metrics
    return metrics


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[JobStore, Depends(get_store)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]


def key_owner(key: str) -> str:
    """The owner id stored with jobs: a hash of the key, never the key itself."""
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def get_owner(
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> str:
    """The caller's owner id: :data:`~service.jobs.OPEN_OWNER` (``""``) when the service runs
    open, else the key's hash.

    Raises
    ------
    ServiceError
        ``unauthorized`` when keys are configured and no valid one was sent.
    """
    if not settings.api_keys:
        return OPEN_OWNER
    if credentials is not None and credentials.scheme.lower() == "bearer":
        token = credentials.credentials.encode()
        for key in settings.api_keys:
            if hmac.compare_digest(token, key.encode()):
                return key_owner(key)
    raise ServiceError(
        "unauthorized",
        "send 'Authorization: Bearer <key>' with a valid API key",
        headers={"WWW-Authenticate": 'Bearer realm="scanclean"'},
    )


OwnerDep = Annotated[str, Depends(get_owner)]
