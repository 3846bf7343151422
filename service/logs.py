"""Structured logs: one JSON object per line, carrying the request id and job id.

The ids live in context variables: the request middleware sets ``request_id`` for everything
logged while handling a request, and routes set ``job_id`` once they know it.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from contextvars import ContextVar
from typing import Any

request_id_var: ContextVar[str | None] = ContextVar("request_id", default=None)
job_id_var: ContextVar[str | None] = ContextVar("job_id", default=None)

_RESERVED = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {
    "message",
    "asctime",
    "color_message",
}


class JsonFormatter(logging.Formatter):
    """Format a record as one JSON line: ts, level, logger, msg, ids, and any ``extra``."""

    def format(self, record: logging.LogRecord) -> str:
        doc: dict[str, Any] = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        request_id = getattr(record, "request_id", None) or request_id_var.get()
        job_id = getattr(record, "job_id", None) or job_id_var.get()
        if request_id:
            doc["request_id"] = request_id
        if job_id:
            doc["job_id"] = job_id
        for key, value in vars(record).items():
            if key not in _RESERVED and key not in doc and not key.startswith("_"):
                doc[key] = value
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc, default=str)


def configure_logging(level: str) -> None:
    """Send the ``scanclean`` and ``uvicorn`` loggers to stderr as JSON lines, and every other
    logger's warnings and errors too.

    The root logger gets the same handler because a library logging to a logger nobody set up
    (python-multipart's ``No boundary found in multipart body`` on a malformed upload) reached
    Python's last-resort handler, which writes the bare message: a plain-text line among the
    JSON ones. Such a line is kept, not silenced: the client's 422 says what was wrong, but the
    access log gives the operator only the status, and this line, now carrying the request id,
    gives the why.
    """
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    for name in ("scanclean", "uvicorn", "uvicorn.error"):
        logger = logging.getLogger(name)
        logger.handlers = [handler]
        logger.setLevel(level.upper())
        logger.propagate = False
    root = logging.getLogger()
    root.handlers = [handler]
    root.setLevel(_root_level(level))
    logging.getLogger("uvicorn.access").disabled = True  # the middleware logs each request


def _root_level(level: str) -> int:
    """The root logger's level: libraries' info and debug lines stay out (the root's own
    default), unless the service's ``level`` is stricter still."""
    return max(logging.WARNING, logging.getLevelNamesMapping()[level.upper()])


def adopt_loggers(*names: str) -> None:
    """Send the loggers ``names`` of a library that set up its own handlers (``distributed``
    writes plain text) to the JSON lines, once :func:`configure_logging` has run (else leave
    them: a command-line run keeps the library's own)."""
    ours = logging.getLogger("scanclean").handlers
    if not any(isinstance(h.formatter, JsonFormatter) for h in ours):
        return
    for name in names:
        logger = logging.getLogger(name)
        logger.handlers = list(ours)
        logger.propagate = False


def uvicorn_log_config(level: str) -> dict[str, Any]:
    """A ``logging.config`` dict for uvicorn that uses :class:`JsonFormatter`."""
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "formatters": {"json": {"()": f"{__name__}.JsonFormatter"}},
        "handlers": {
            "stderr": {
                "class": "logging.StreamHandler",
                "formatter": "json",
                "stream": "ext://sys.stderr",
            }
        },
        "loggers": {
            name: {"handlers": ["stderr"], "level": level.upper(), "propagate": False}
            for name in ("scanclean", "uvicorn", "uvicorn.error")
        }
        | {"uvicorn.access": {"handlers": [], "level": "WARNING", "propagate": False}},
        # as configure_logging does: other libraries' lines are JSON too
        "root": {"handlers": ["stderr"], "level": _root_level(level)},
    }
