"""The station file's `processing:` URLs: which queue, which shared storage.

Like the serial endpoints, a back-end is named by a URL, so a single station, a farm
and the tests differ only in their station file:

    queue:   sqlite://                          the data dir's SQLite queue (default)
             celery+redis://HOST:PORT/DB?OPTS   Celery, Redis as broker and result backend
    storage: /mnt/farm/scans                    a path every machine mounts (NFS, shared disk)
             s3://BUCKET/PREFIX?endpoint=URL    an object store through fsspec + s3fs

Each parser returns a problem string (for station/schema.py's messages) or the parsed
value; nothing here opens a connection.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from urllib.parse import parse_qsl, urlsplit

# Celery / kombu options a queue URL may carry (everything else is a typo: refused)
QUEUE_OPTIONS = {
    "visibility_timeout": float,   # s: an unacknowledged task is delivered again after this
    "restore_interval": float,     # s: how often a worker looks for such tasks
    "queue": str,                  # the Celery queue name (one farm, several station groups)
    "result_expires": float,       # s: how long results stay in Redis
}


@dataclass(frozen=True)
class QueueURL:
    backend: str                   # "sqlite" or "celery"
    url: str                       # as written
    broker: str = ""               # redis://HOST:PORT/DB for celery
    options: dict = field(default_factory=dict)

    @property
    def visibility_timeout(self) -> float:
        return float(self.options.get("visibility_timeout", 3600.0))

    @property
    def queue_name(self) -> str:
        return str(self.options.get("queue", "station"))


def parse_queue_url(url: str) -> QueueURL:
    problem = queue_url_problem(url)
    if problem:
        raise ValueError(f"processing queue URL {url!r}: {problem}")
    parts = urlsplit(url)
    if parts.scheme == "sqlite":
        return QueueURL("sqlite", url)
    opts = {k: QUEUE_OPTIONS[k](v) for k, v in parse_qsl(parts.query)}
    broker = f"redis://{parts.netloc}{parts.path or '/0'}"
    return QueueURL("celery", url, broker, opts)


def queue_url_problem(url: str) -> str | None:
    """Why `url` is not a processing queue URL, or None."""
    if not isinstance(url, str):
        return "expected a string"
    parts = urlsplit(url)
    if parts.scheme == "sqlite":
        if parts.netloc or parts.path or parts.query:
            return "sqlite:// takes nothing after it (the queue is the data dir's station.sqlite3)"
        return None
    if parts.scheme != "celery+redis":
        return "scheme must be sqlite:// or celery+redis://HOST:PORT/DB"
    try:
        port = parts.port
    except ValueError:
        return "celery+redis://HOST:PORT/DB with a port 1-65535"
    if not parts.hostname or (port is not None and not 0 < port < 65536):
        return "celery+redis://HOST:PORT/DB needs a host"
    db = parts.path.lstrip("/")
    if db and not db.isdigit():
        return f"the Redis database must be a number, got {db!r}"
    try:
        pairs = parse_qsl(parts.query, strict_parsing=bool(parts.query))
    except ValueError:
        return f"cannot read the options {parts.query!r} (KEY=VALUE&...)"
    for k, v in pairs:
        if k not in QUEUE_OPTIONS:
            return f"unknown option {k!r} (options: {', '.join(QUEUE_OPTIONS)})"
        try:
            val = QUEUE_OPTIONS[k](v)
        except ValueError:
            return f"option {k} must be a number, got {v!r}"
        if QUEUE_OPTIONS[k] is float and not val > 0:
            return f"option {k} must be positive, got {v!r}"
    return None


@dataclass(frozen=True)
class StorageURL:
    kind: str                      # "path" or "s3"
    url: str                       # as written
    root: str                      # an absolute path, or s3://bucket/prefix (no trailing /)
    endpoint: str | None = None    # s3: the endpoint URL (MinIO, Ceph, a test server)

    def fs_options(self) -> dict:
        """fsspec/s3fs options; credentials come from the environment (AWS_ACCESS_KEY_ID ...)."""
        return {"client_kwargs": {"endpoint_url": self.endpoint}} if self.endpoint else {}


def parse_storage_url(url: str) -> StorageURL:
    problem = storage_url_problem(url)
    if problem:
        raise ValueError(f"processing storage URL {url!r}: {problem}")
    if url.startswith("/"):
        return StorageURL("path", url, url.rstrip("/") or "/")
    parts = urlsplit(url)
    endpoint = dict(parse_qsl(parts.query)).get("endpoint")
    return StorageURL("s3", url, f"s3://{parts.netloc}{parts.path.rstrip('/')}", endpoint)


def storage_url_problem(url: str) -> str | None:
    """Why `url` is not a shared storage root, or None."""
    if not isinstance(url, str) or not url:
        return "expected a path or s3:// URL"
    if url.startswith("/"):
        if any(p in ("..", ".") for p in url.split("/")):
            return "the path must not contain '.' or '..'"
        return None
    parts = urlsplit(url)
    if parts.scheme != "s3":
        return "an absolute path every machine mounts, or s3://BUCKET/PREFIX"
    if not parts.netloc:
        return "s3://BUCKET/PREFIX needs a bucket"
    if any(p in ("..", ".") for p in parts.path.split("/")):
        return "the prefix must not contain '.' or '..'"
    try:
        pairs = parse_qsl(parts.query, strict_parsing=bool(parts.query))
    except ValueError:
        return f"cannot read the options {parts.query!r}"
    for k, v in pairs:
        if k != "endpoint":
            return f"unknown option {k!r} (options: endpoint)"
        if not v.startswith(("http://", "https://")):
            return f"endpoint must be an http:// or https:// URL, got {v!r}"
    return None
