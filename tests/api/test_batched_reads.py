"""The long polls' batched re-reads (backend.admission.BatchedReads): many reads, one query."""

from __future__ import annotations

import asyncio

import pytest

from backend.admission import BatchedReads, PollReads


class NoSuchRunError(Exception):
    pass


def test_reads_made_together_go_as_one_call_and_each_gets_its_own_value() -> None:
    calls: list[list[int]] = []

    def read_many(keys: list[int]) -> dict[int, str]:
        calls.append(sorted(keys))
        return {k: f"run {k}" for k in keys if k != 13}

    async def scenario() -> list[object]:
        reads = BatchedReads(read_many, PollReads(), missing=NoSuchRunError)
        together = await asyncio.gather(*(reads.read(k) for k in (1, 2, 2, 3, 13)),
                                        return_exceptions=True)
        later = await reads.read(4)
        return [*together, later, reads.batches]

    out = asyncio.run(scenario())
    assert out[:4] == ["run 1", "run 2", "run 2", "run 3"]
    assert isinstance(out[4], NoSuchRunError)  # a run that does not exist: its reader alone fails
    assert out[5:] == ["run 4", 2]
    assert calls == [[1, 2, 3, 13], [4]]  # one call per batch, each key once


def test_a_failed_batch_fails_each_of_its_readers() -> None:
    def read_many(keys: list[int]) -> dict[int, str]:
        raise RuntimeError("database gone")

    async def scenario() -> list[BaseException | str]:
        reads = BatchedReads(read_many, PollReads(), missing=NoSuchRunError)
        return await asyncio.gather(reads.read(1), reads.read(2), return_exceptions=True)

    out = asyncio.run(scenario())
    assert all(isinstance(e, RuntimeError) for e in out)


def test_a_cancelled_reader_leaves_the_others_their_answer() -> None:
    async def scenario() -> str:
        reads = BatchedReads(lambda keys: {k: "ok" for k in keys}, PollReads(),
                             missing=NoSuchRunError)
        gone = asyncio.create_task(reads.read(1))
        stays = asyncio.create_task(reads.read(1))
        await asyncio.sleep(0)
        gone.cancel()
        with pytest.raises(asyncio.CancelledError):
            await gone
        return await stays

    assert asyncio.run(scenario()) == "ok"
