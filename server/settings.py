"""Every setting of dmp-coach in one place (environment prefix ``DMP_COACH_``)."""

from __future__ import annotations

from pathlib import Path

import platformdirs
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


def default_data_dir() -> Path:
    return Path(platformdirs.user_data_dir("dmp-coach", appauthor=False))


class Settings(BaseSettings):
    """Settings shared by all processes; command-line flags override them."""

    model_config = SettingsConfigDict(env_prefix="DMP_COACH_", extra="ignore", env_ignore_empty=True)

    # Zenoh fabric
    zenoh_listen: str = Field("tcp/127.0.0.1:7447", description="router listen endpoint")
    zenoh_connect: str = Field("tcp/127.0.0.1:7447", description="endpoint(s) clients connect to, comma-separated")
    zenoh_user: str | None = Field(None, description="zenoh user (usrpwd authentication)")
    zenoh_password: str | None = Field(None, description="zenoh password (usrpwd authentication)")
    zenoh_password_file: Path | None = Field(None, description="file whose first line is the zenoh password")
    # TLS (tls/ endpoints), PEM files; the router then requires client certificates (mTLS)
    zenoh_tls_root_ca: str | None = Field(None, description="CA certificate that signs every host's certificate")
    zenoh_tls_certificate: str | None = Field(None, description="this host's certificate")
    zenoh_tls_private_key: str | None = Field(None, description="this host's private key")
    service_id: str = "main"

    # Control loop
    control_period_s: float = 0.002
    telemetry_period_s: float = 0.02
    gesture_timeout_s: float = 0.2
    #: SCHED_FIFO priority of the service's scheduler thread when the process may set it (root or
    #: CAP_SYS_NICE; otherwise it runs at normal priority, logged); 0: never
    realtime_priority: int = Field(50, ge=0, le=99)
    #: record every session to MCAP in DATA_DIR/recordings
    record_sessions: bool = True

    # Storage
    data_dir: Path = Field(default_factory=default_data_dir)
    #: the store (docs/store.md): unset or "sqlite" the SQLite file DATA_DIR/dmp-coach.sqlite3;
    #: "postgresql://[user@]host[:port]/dbname" a PostgreSQL database (a fleet's shared store)
    store: str | None = Field(None, description="sqlite (DATA_DIR/dmp-coach.sqlite3) or a postgresql:// URL")

    # API and viewer
    api_host: str = "127.0.0.1"
    api_port: int = 8000
    meshcat_host: str = "127.0.0.1"
    meshcat_port: int = 7000
    meshcat_enabled: bool = True
    #: a request's headers / its body must arrive within these many seconds, or 408 and closed
    api_header_timeout_s: float = Field(10.0, gt=0.0, le=3600.0)
    api_body_timeout_s: float = Field(20.0, gt=0.0, le=3600.0)
    #: the built dashboard the API serves at /: unset, client_web/dist (`npm run build`); the
    #: browser tests set client_web/dist-test, the build with the test hook (client_web/README.md)
    dashboard_dir: Path | None = Field(None, description="the built dashboard served at / (unset: client_web/dist)")

    # Calibration: point sets that no rigid transform fits are refused
    calibration_max_rms_m: float = Field(0.05, gt=0.0, description="largest RMS residual of a calibration, metres")

    # Embedded default (`dmp-coach up`)
    default_robots: str = Field("planar3,talos_left_arm", description="robot models to simulate, comma-separated")
    #: the supervisor's status file (restarts per child, last exits), set by `up` for the API's /api/health
    supervisor_status: Path | None = Field(None, description="JSON status file written by dmp-coach up")


def get_settings(**overrides) -> Settings:
    """Settings from the environment, with explicit (non-None) overrides applied."""
    return Settings(**{k: v for k, v in overrides.items() if v is not None})
