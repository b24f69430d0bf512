"""Where per-map caches and transcripts go: ``MAP/cache/`` and ``MAP/transcripts/``, or, when the
map directory cannot be written (a read-only mount, someone else's map), the XDG folders
``$XDG_CACHE_HOME/tagmap/maps/<map>/`` and ``$XDG_STATE_HOME/tagmap/transcripts/<map>/``
(defaults ``~/.cache`` and ``~/.local/state``), where ``<map>`` is the map folder's name plus a
short hash of its absolute path."""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

CACHE_DIR = "cache"
TRANSCRIPTS_DIR = "transcripts"


def _writable(d: Path) -> bool:
    """True when a file can be created in ``d`` (made if missing). Tested by writing, not by
    permission bits (root ignores those; read-only mounts refuse anyway)."""
    try:
        d.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=d, prefix=".write-test-", delete=True):
            pass
        return True
    except OSError:
        return False


def _map_key(map_dir: Path) -> str:
    full = str(Path(map_dir).resolve())
    return f"{Path(full).name or 'map'}-{hashlib.sha256(full.encode()).hexdigest()[:10]}"


def _xdg(var: str, default: str) -> Path:
    v = os.environ.get(var)
    return Path(v) if v and os.path.isabs(v) else Path.home() / default


def user_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/tagmap`` (default ``~/.cache/tagmap``): caches not tied to one map."""
    return _xdg("XDG_CACHE_HOME", ".cache") / "tagmap"


def cache_dir(map_dir: str | os.PathLike) -> Path:
    """``MAP/cache`` if writable, else the XDG cache folder of this map."""
    d = Path(map_dir) / CACHE_DIR
    if _writable(d):
        return d
    return _xdg("XDG_CACHE_HOME", ".cache") / "tagmap" / "maps" / _map_key(Path(map_dir))


def transcripts_dir(map_dir: str | os.PathLike) -> Path:
    """``MAP/transcripts`` if writable, else the XDG state folder of this map."""
    d = Path(map_dir) / TRANSCRIPTS_DIR
    if _writable(d):
        return d
    return _xdg("XDG_STATE_HOME", ".local/state") / "tagmap" / "transcripts" / _map_key(Path(map_dir))
