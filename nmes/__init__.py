"""Science core of the NMES knee platform: numpy and torch only, no web, SQL or Celery."""

__version__ = "0.1.0"
