"""The offline demo session: every step runs and the report holds the figures."""

from __future__ import annotations

from pathlib import Path

import pytest

from nmes_cli.main import main


@pytest.mark.slow  # a whole simulated session with training and tuning
def test_demo_runs_a_whole_session_and_writes_the_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "demo.html"
    assert main(["demo", "--offline", "--condition", "sci", "--seed", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "rho tests:" in printed and "identification run: 40 s" in printed
    assert printed.count("RMSE") == 4  # sine and step, empirical and tuned
    page = out.read_text()
    assert page.count("plotly.js v") == 1          # plotly.js inlined once, no CDN
    assert "<script src=" not in page             # nothing fetched at view time
    assert page.count('class="plotly-graph-div"') == 6  # rho, identification, four runs
    assert "knee angle (deg)" in page and "pulse width (us)" in page


def test_port_free_as_the_server_binds_it() -> None:
    """A port with a listener is taken; one whose connections are only in TIME_WAIT (a demo
    just stopped) is free, as for uvicorn's SO_REUSEADDR bind: a restarted demo keeps its URL."""
    import socket

    from nmes_cli.demo_cmd import port_free

    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    client = socket.create_connection(("127.0.0.1", port))
    accepted, _ = listener.accept()
    assert not port_free("127.0.0.1", port)
    accepted.close()  # the server side closes first: its end of the connection waits in TIME_WAIT
    client.close()
    listener.close()
    assert port_free("127.0.0.1", port)
