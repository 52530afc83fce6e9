"""Deployment settings shared by the API and the workers, read from ``FACEFIT_*`` environment variables.

Every limit the service enforces is here; ``docs/service.md`` documents each one. The API and
the workers read the same variables, so one environment (or one ``.env`` / compose file)
configures a whole deployment, whichever machine each process runs on.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MB = 1024 * 1024


def _default_model_dir() -> Path:
    from engine._paths import model_dir

    return model_dir()


class Settings(BaseSettings):
    """facefit service settings (environment variables ``FACEFIT_<NAME>``, case-insensitive)."""

    model_config = SettingsConfigDict(env_prefix="FACEFIT_", extra="ignore", frozen=True)

    # --- where things are
    redis_url: str = Field("redis://127.0.0.1:6379/0", description="Redis holding the queue, job state and results")
    model_dir: Path = Field(default_factory=_default_model_dir,
                            description="folder of .npz models, each named by its file stem")
    default_model: str = Field("default", description="model used when a request names none")
    queue_name: str = Field("fits", description="RQ queue the API enqueues on and workers listen to")
    key_prefix: str = Field("facefit", description="prefix of facefit's own Redis keys (results, cancel flags)")

    # --- results
    result_store: Literal["redis", "filesystem"] = Field("redis", description="where mesh/report/overlay are kept")
    result_dir: Path = Field(Path("results"), description="folder of the filesystem result store (shared by "
                                                          "API and workers, e.g. an NFS mount)")
    result_ttl: int = Field(24 * 3600, ge=1, description="seconds results and finished job records are kept")
    failure_ttl: int = Field(24 * 3600, ge=1, description="seconds failed/cancelled job records are kept")
    queued_ttl: int = Field(6 * 3600, ge=1, description="seconds a job may wait in the queue before it is dropped")

    # --- input limits
    max_upload_bytes: int = Field(15 * MB, ge=1024, description="largest accepted image upload (bytes), "
                                                                "enforced while the body is read")
    max_pixels: int = Field(40_000_000, ge=1, description="largest accepted image (width x height), checked "
                                                          "from the file header before decoding")
    max_concurrent_decodes: int = Field(4, ge=1, description="images the API decodes at once (a 40 MP photo "
                                                             "takes 120 MB while it is checked)")
    max_queued_jobs: int = Field(1000, ge=1, description="POST answers 503 while this many jobs are waiting")
    max_photos: int = Field(8, ge=1, le=32, description="most photos of one person in one fit (several 'image' "
                                                        "parts; each photo meets every per-photo limit)")

    # --- fit option bounds (enforced by the request schema)
    max_population: int = Field(500, ge=4, description="largest GA population a request may ask for")
    max_generations: int = Field(5000, ge=1, description="largest number of GA generations")
    max_iterations: int = Field(50000, ge=1, description="largest number of SGD iterations")
    max_time_limit: float = Field(600.0, gt=0, description="largest per-fit time limit a request may ask for (s)")

    # --- jobs and workers
    job_timeout: int = Field(900, ge=1, description="seconds a job may run before the worker kills it")
    job_retries: int = Field(1, ge=0, description="times a job whose worker died is re-queued")
    heartbeat_interval: int = Field(5, ge=1, description="seconds between a busy worker's heartbeats")
    heartbeat_grace: int = Field(20, ge=1, description="seconds after a missed heartbeat before a job counts as "
                                                       "abandoned (its worker died)")
    maintenance_interval: int = Field(30, ge=1, description="seconds between a worker's queue clean-ups "
                                                            "(abandoned jobs are failed or re-queued)")
    progress_interval: float = Field(0.5, gt=0, description="seconds between progress writes from a running fit")
    preload_models: bool = Field(True, description="worker loads every model at start-up, before forking jobs")
    fit_threads: int = Field(0, ge=0, le=2, description="threads a worker's fit evaluates its population on (1 or "
                                                        "2; the results are the same either way); 0: two when two "
                                                        "CPUs are free as the job starts, else one")
    overlay_max_pixels: int = Field(2_000_000, ge=1, description="largest overlay.png (width x height): a bigger "
                                                                 "photo's overlay is drawn smaller (the default is "
                                                                 "engine.output.OVERLAY_MAX_PIXELS, the CLI's)")

    # --- access (no keys: every client may use the API, as for local use)
    api_keys: SecretStr = Field(SecretStr(""), description="comma-separated API keys; when set, every /v1/ request "
                                                            "needs 'Authorization: Bearer KEY'")
    api_keys_file: Path | None = Field(None, description="file of API keys, one per line ('#' starts a comment); "
                                                         "added to FACEFIT_API_KEYS")
    max_active_fits_per_key: int = Field(10, ge=1, description="queued + running fits one API key may have; "
                                                               "more answer 429")

    # --- HTTP server
    host: str = Field("127.0.0.1", description="facefit serve: address to bind")
    port: int = Field(8000, ge=0, le=65535, description="facefit serve: port")
    workers: int = Field(1, ge=1, description="facefit serve: uvicorn worker processes")
    redis_timeout: float = Field(2.0, gt=0, description="seconds before a Redis call counts as failed (503)")

    @model_validator(mode="after")
    def _time_limit_fits_in_job(self) -> "Settings":
        if self.max_time_limit > self.job_timeout:
            raise ValueError(f"FACEFIT_MAX_TIME_LIMIT ({self.max_time_limit:g} s) must not exceed "
                             f"FACEFIT_JOB_TIMEOUT ({self.job_timeout} s)")
        return self

    @classmethod
    def defaults(cls) -> "Settings":
        """The documented defaults, ignoring the environment (used for the OpenAPI export)."""
        return cls.model_construct()

    def api_key_list(self) -> list[str]:
        """The configured API keys (``FACEFIT_API_KEYS`` and the lines of ``FACEFIT_API_KEYS_FILE``)."""
        keys = [k.strip() for k in self.api_keys.get_secret_value().split(",")]
        if self.api_keys_file is not None:
            text = Path(self.api_keys_file).read_text(encoding="utf-8")
            keys += [line.split("#", 1)[0].strip() for line in text.splitlines()]
        return [k for k in keys if k]

    def key(self, *parts: str) -> str:
        """A facefit Redis key: ``<key_prefix>:<part>:<part>…``."""
        return ":".join((self.key_prefix, *parts))


def describe_settings_error(exc: Exception) -> str:
    """One line per bad setting, named by its environment variable."""
    errors = getattr(exc, "errors", None)
    if not callable(errors):
        return str(exc)
    parts = []
    for err in errors():
        loc = [str(p) for p in err.get("loc", ())]
        name = f"FACEFIT_{loc[0].upper()}" if loc else "settings"
        parts.append(f"{name}: {err.get('msg')} (got {err.get('input')!r})" if loc else str(err.get("msg")))
    return "bad setting: " + "; ".join(parts)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings, read from the environment once."""
    return Settings()


def settings_from_cli(args, flag_to_env: dict[str, str]) -> "Settings | None":
    """Settings for a command (``facefit serve`` / ``facefit worker``): the flags that were given
    override their ``FACEFIT_*`` variables. On an invalid value, print one line naming the variable
    and return ``None`` (the command then exits with status 2)."""
    import os
    import sys

    for flag, env in flag_to_env.items():
        value = getattr(args, flag, None)
        if value is not None and value != "":
            os.environ[env] = str(value)
    get_settings.cache_clear()
    try:
        return get_settings()
    except ValueError as exc:  # pydantic's ValidationError
        print(f"facefit: {describe_settings_error(exc)}", file=sys.stderr)
        return None
