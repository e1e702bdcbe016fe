"""``nmes bench api --devices``'s device client (plain HTTP/1.1, connections of each device's
own) against a real uvicorn server: every chunk, heartbeat and finish report arrives."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from nmes_cli import bench_devices
from nmes_cli.bench_api import start_server, stop_server
from nmes_cli.demo_cmd import free_port


@pytest.mark.slow  # a uvicorn server
def test_the_bench_devices_deliver_every_chunk_and_their_finish(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'bench.sqlite3'}"
    run_s = 1.5
    devices = bench_devices.setup(url, 3, run_s)
    port = free_port()
    proc = start_server(url, port, 1)
    try:
        cpu_before = bench_devices.server_cpu_s(proc.pid)
        stats, _ = asyncio.run(bench_devices.simulate("127.0.0.1", port, devices, run_s,
                                                      fast=False))
        cpu_after = bench_devices.server_cpu_s(proc.pid)
    finally:
        stop_server(proc)
    # the server's own CPU is read from its process group (the bench's steadier figure)
    assert cpu_after["api_user"] + cpu_after["api_system"] > (
        cpu_before["api_user"] + cpu_before["api_system"])
    n_chunks = int(run_s / bench_devices.CHUNK_S)
    for device in stats:
        assert device.errors == []
        assert len(device.put_ms) == n_chunks and len(device.finish_ms) == 1
    samples = n_chunks * int(bench_devices.CHUNK_S * bench_devices.RATE_HZ)
    assert bench_devices.recordings_complete(url, devices, samples) == len(devices)
    out = bench_devices.summarise(stats, 2.0, complete=len(devices), fast=False, workers=1,
                                  run_s=run_s, n_chunks=n_chunks)
    assert out["puts_answered"] == n_chunks * len(devices) and out["answers_503"] == 0
