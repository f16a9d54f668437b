"""Structured logs with the standard library: key=value text, or one JSON object per line.

Anything passed as `extra={...}` to a logging call becomes a field, so that
`log.info("transition log open", extra={"rows": n})` is greppable as text
and queryable as JSON. uvicorn's loggers are routed through the same handler.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import logging
import re
import sys
from typing import Any

_RESERVED = frozenset(logging.LogRecord("", 0, "", 0, "", None, None).__dict__) | {
    "message", "asctime", "taskName", "color_message"}


def _fields(record: logging.LogRecord) -> dict[str, Any]:
    return {k: v for k, v in record.__dict__.items() if k not in _RESERVED}


def _time(record: logging.LogRecord) -> str:
    return dt.datetime.fromtimestamp(record.created, dt.UTC).isoformat(timespec="milliseconds")


_SECRET_PARAM = re.compile(
    r"(?i)([?&][^=&#\s]*(?:token|auth|key|secret|pass|jwt|bearer|sig|session|cred)"
    r"[^=&#\s]*=)[^&#\s\"]*")
"""A query parameter that may carry a credential (`?token=...`) in a logged path."""
_QUERY = re.compile(r"\?[^\s\"]*")


class UvicornRecords(logging.Filter):
    """What uvicorn logs, made fit for a shared log: credentials in a logged query string
    redacted (the service reads tokens from headers only, but a client may put one in
    the query), and a peer's invalid UTF-8 text frame (which uvicorn answers by closing,
    1007, as RFC 6455 asks) a warning, not an ERROR with a traceback any client can write
    into the log."""

    def filter(self, record: logging.LogRecord) -> bool:
        if not record.name.startswith("uvicorn"):
            return True
        if isinstance(record.args, tuple) and record.args:
            # The stream takes no query at all: a WebSocket line loses all of it (uvicorn
            # logs it whatever the access-log setting); another line, what looks secret.
            ws = isinstance(record.msg, str) and '"WebSocket %s"' in record.msg
            record.args = tuple(
                (_QUERY.sub("?<redacted>", a) if ws else _SECRET_PARAM.sub(r"\1<redacted>", a))
                if isinstance(a, str) and "?" in a else a for a in record.args)
        if record.msg == "Invalid UTF-8 sequence received from client.":
            record.levelno, record.levelname = logging.WARNING, "WARNING"
            record.exc_info, record.exc_text = None, None
            record.msg = "closed a WebSocket (1007) whose text frame was not UTF-8"
        elif record.msg == "Exception in ASGI application\n" and record.exc_info and \
                isinstance(record.exc_info[1], asyncio.CancelledError):
            # A request the stop cancelled once SHUTDOWN_GRACE_S had passed (uvicorn has
            # said so just before): no failure of the service, and never acknowledged.
            record.levelno, record.levelname = logging.WARNING, "WARNING"
            record.exc_info, record.exc_text = None, None
            record.msg = ("a request still in flight at the end of the stop's grace was "
                          "cancelled unanswered (nothing of it was acknowledged)")
        return True


UVICORN_RECORDS = UvicornRecords()


class JsonFormatter(logging.Formatter):
    """One JSON object per record: ts, level, logger, message and the extra fields."""

    def format(self, record: logging.LogRecord) -> str:
        doc: dict[str, Any] = {"ts": _time(record), "level": record.levelname,
                               "logger": record.name, "message": record.getMessage()}
        doc.update(_fields(record))
        if record.exc_info:
            doc["exc_info"] = self.formatException(record.exc_info)
        return json.dumps(doc, default=str)


class TextFormatter(logging.Formatter):
    """`ts LEVEL logger: message key=value ...` for people reading a terminal."""

    def format(self, record: logging.LogRecord) -> str:
        extra = " ".join(f"{k}={v!r}" if isinstance(v, str) and " " in v else f"{k}={v}"
                         for k, v in _fields(record).items())
        line = f"{_time(record)} {record.levelname:<7} {record.name}: {record.getMessage()}"
        if extra:
            line += " " + extra
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


def configure_logging(level: str = "INFO", json_lines: bool = False) -> None:
    """Send every log record (ours and uvicorn's) to stderr in one format."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if json_lines else TextFormatter())
    root = logging.getLogger()
    root.handlers = [handler]
    root.setLevel(level)
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        lg = logging.getLogger(name)
        lg.handlers = []
        lg.propagate = True
        # On the loggers that make the records: every handler gets them redacted.
        lg.addFilter(UVICORN_RECORDS)
