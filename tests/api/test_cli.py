"""``nmes migrate`` and ``nmes create-admin`` on a fresh SQLite file."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import inspect, select

from backend.db import make_engine, make_sessionmaker
from backend.models import Base, User
from backend.services import accounts
from nmes_cli.main import main


@pytest.mark.slow
def test_migrate_then_create_admin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    url = f"sqlite:///{tmp_path}/new/nmes.sqlite3"
    assert main(["migrate", "--url", url]) == 0
    engine = make_engine(url)
    assert set(Base.metadata.tables) <= set(inspect(engine).get_table_names())
    monkeypatch.setenv("NMES_ADMIN_PASSWORD", "first-admin-pw")
    assert main(["create-admin", "--clinic", "Clinic A", "--username", "root", "--url", url]) == 0
    assert main(["create-admin", "--clinic", "Clinic A", "--username", "root", "--url", url]) == 2
    assert "taken" in capsys.readouterr().err
    with make_sessionmaker(engine)() as db:
        user = db.scalar(select(User).where(User.username == "root"))
        assert user is not None and user.role == "platform_admin"  # the first admin: every clinic
        assert accounts.password_hasher().verify("first-admin-pw", user.password_hash)
    engine.dispose()


def test_migrate_says_what_is_wrong_with_the_database_url(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["migrate", "--url", "not-a-url"]) == 2
    assert "not a database URL" in capsys.readouterr().err
    # a port nothing listens on (port 1 is never a PostgreSQL server here)
    assert main(["migrate", "--url", "postgresql+psycopg://nobody@127.0.0.1:1/x"]) == 1
    assert "cannot reach the database" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["serve", "demo"])
@pytest.mark.parametrize("port", ["99999", "-1", "http"])
def test_a_bad_port_is_refused_by_the_parser(command: str, port: str,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([command, "--port", port])
    assert exc.value.code == 2
    assert "argument --port" in capsys.readouterr().err
