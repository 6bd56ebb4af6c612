"""The admin API's bearer token: from settings, or generated once and kept next to the DB.

A generated token is written with 0600 permissions (created with O_EXCL, so two servers
starting at once cannot both write one) and logged as created exactly once; later starts read
it back. The token itself is never logged: ``ugvedge edge`` prints it once, to its own stderr,
when it creates it; afterwards read it from the file.
"""

from __future__ import annotations

import logging
import os
import secrets
import stat
from pathlib import Path

log = logging.getLogger(__name__)


def token_path(db_path: Path) -> Path:
    return db_path.with_name(db_path.name + ".admin_token")


def resolve_admin_token(configured: str | None, db_path: Path) -> tuple[str, bool]:
    """(token, created): the configured token, else the stored one, else a new one stored at
    ``token_path`` (created=True: the caller shows it once to whoever started the edge)."""
    if configured:
        return configured, False
    path = token_path(db_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(32)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        mode = stat.S_IMODE(path.stat().st_mode)
        if mode & 0o077:
            log.warning("admin token file %s has permissions %o; tightening to 600", path, mode)
            os.chmod(path, 0o600)
        stored = path.read_text().strip()
        if not stored:
            raise RuntimeError(
                f"admin token file {path} is empty; delete it to regenerate"
            ) from None
        return stored, False
    with os.fdopen(fd, "w") as fh:
        fh.write(token + "\n")
    log.warning(
        "admin token created at %s (mode 600); send it as 'Authorization: Bearer "
        "<token>' to change strategies",
        path,
    )
    return token, True
