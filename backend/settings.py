"""Backend settings from the environment (pydantic-settings); never read at import time."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DEFAULT_SECRET_KEY = "dev-insecure-secret-key-change-me"


class Settings(BaseSettings):
    """Configuration of one API process.

    Environment names: ``DATABASE_URL``, ``REDIS_URL``, ``CELERY_BROKER_URL``, ``SECRET_KEY``,
    ``NMES_ENV``, ``NMES_DATA_DIR``.
    """

    model_config = SettingsConfigDict(env_prefix="", extra="ignore", populate_by_name=True)

    database_url: str = Field(default="", alias="DATABASE_URL")
    redis_url: str | None = Field(default=None, alias="REDIS_URL")
    celery_broker_url: str | None = Field(default=None, alias="CELERY_BROKER_URL")
    secret_key: str = Field(default=DEFAULT_SECRET_KEY, alias="SECRET_KEY")
    env: Literal["development", "production"] = Field(default="development", alias="NMES_ENV")
    data_dir: Path = Field(default=Path("var"), alias="NMES_DATA_DIR")
    session_max_age_s: int = 12 * 3600
    login_max_failures: int = 5
    login_window_s: int = 15 * 60
    cookie_secure: bool | None = None
    """Secure flag of the cookies; ``None`` = on in production only."""

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if self.env == "production" and self.secret_key == DEFAULT_SECRET_KEY:
            raise ValueError("NMES_ENV=production refuses the default SECRET_KEY: set SECRET_KEY")
        if not self.database_url:
            self.database_url = f"sqlite:///{(self.data_dir / 'nmes.sqlite3').as_posix()}"
        return self

    @property
    def secure_cookies(self) -> bool:
        """Whether cookies carry the Secure flag."""
        return self.env == "production" if self.cookie_secure is None else self.cookie_secure
