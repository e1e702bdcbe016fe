# The one image of docker-compose.yml (api, worker, migrate, bridge): the nmes console script.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NMES_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/data/numba-cache

WORKDIR /app

# The CPU build of torch first, pinned: nothing installed later may pull a CUDA build.
RUN pip install --index-url https://download.pytorch.org/whl/cpu "torch==2.13.0"

# The code is installed in place (editable): alembic.ini, migrations/ and frontend/ are found
# beside the packages, as in a clone.
COPY pyproject.toml README.md alembic.ini ./
COPY nmes ./nmes
COPY nmes_cli ./nmes_cli
COPY backend ./backend
COPY workers ./workers
COPY bridge ./bridge
COPY frontend ./frontend
COPY migrations ./migrations
RUN pip install -e . \
    && useradd --create-home --uid 10001 nmes \
    && mkdir -p /data /journal \
    && chown nmes /data /journal

USER nmes
EXPOSE 8000
CMD ["nmes", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-migrate"]
