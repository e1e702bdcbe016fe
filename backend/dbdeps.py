"""The per-request database session dependency."""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Annotated

import anyio
from fastapi import Depends, Request
from sqlalchemy.orm import Session


def _end(db: Session, commit: bool) -> None:
    """Commit (or roll back) and close: the end of a request's session."""
    try:
        if commit:
            db.commit()
        else:
            db.rollback()
    except BaseException:
        db.rollback()
        raise
    finally:
        db.close()


async def get_db(request: Request) -> AsyncIterator[Session]:
    """A session per request, committed when the route returns (before the answer is sent),
    rolled back on error.

    Opening a session does no I/O (it connects at its first statement), so it is made on the
    event loop; its end runs in a thread of its own (not waiting for the thread pool, which
    could wait for this very connection; shielded from cancellation, so the connection always
    goes back to the pool). A session that is in no transaction then is closed on the event
    loop.
    """
    db = request.app.state.sessionmaker()
    try:
        yield db
    except BaseException:
        with anyio.CancelScope(shield=True):
            await anyio.to_thread.run_sync(_end, db, False, limiter=anyio.CapacityLimiter(1))
        raise
    if not db.in_transaction():
        # the route committed itself (or never touched the database): the session holds no
        # connection, so closing it does no I/O and needs no thread
        db.close()
        return
    with anyio.CancelScope(shield=True):
        await anyio.to_thread.run_sync(_end, db, True, limiter=anyio.CapacityLimiter(1))


DbSession = Annotated[Session, Depends(get_db, scope="function")]
