"""Content-addressed on-disk cache of LLM answers, shared across runs and processes.

Layout::

    <root>/<first 2 hex of key>/<full 64-hex sha256 key>.json

The key is the sha256 of the canonical JSON (``sort_keys=True``, ``separators=(",", ":")``,
``ensure_ascii=False``) of the key material: everything that changes the answer (model, messages,
tools, temperature, max_tokens, extra sampling params) and nothing else — in particular never an
API key, an api_base or a timestamp. Values are small JSON documents written atomically
(temporary file in the same directory, fsync, ``os.replace``), so concurrent writers of the same key
just race to install equivalent files and readers never see a partial file. Unreadable or corrupt
entries are logged and treated as misses; the cache never raises on ``get``/``put``.

No litellm import here: the module is cheap and usable on its own.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["DiskCache", "cache_key", "canonical_json"]

log = logging.getLogger(__name__)

CACHE_FORMAT = 1  # bump to invalidate every entry (it is part of the key material)


def canonical_json(obj: Any) -> str:
    """Deterministic JSON text: sorted keys, no whitespace, UTF-8 kept; non-JSON values via str()."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, default=str)


def cache_key(material: dict[str, Any]) -> str:
    """sha256 hex digest of the canonical JSON of ``material`` (plus the cache format version)."""
    payload = {"_format": CACHE_FORMAT, **material}
    return hashlib.sha256(canonical_json(payload).encode("utf-8")).hexdigest()


class DiskCache:
    """A directory of JSON answers addressed by :func:`cache_key`.

    ``get(key)`` returns the stored dict or ``None`` (miss, unreadable or corrupt entry);
    ``put(key, value)`` stores a JSON-serialisable dict atomically and returns whether it did.
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root).expanduser()

    def __repr__(self) -> str:
        return f"DiskCache({str(self.root)!r})"

    @staticmethod
    def key(material: dict[str, Any]) -> str:
        return cache_key(material)

    def path(self, key: str) -> Path:
        if len(key) < 3 or not all(c in "0123456789abcdef" for c in key):
            raise ValueError(f"not a hex cache key: {key!r}")
        return self.root / key[:2] / f"{key}.json"

    def get(self, key: str) -> dict[str, Any] | None:
        p = self.path(key)
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None
        except OSError as e:
            log.warning("llm cache: unreadable entry %s (%s); treating as a miss", p, type(e).__name__)
            return None
        try:
            value = json.loads(text)
        except (json.JSONDecodeError, UnicodeDecodeError, ValueError):
            log.warning("llm cache: corrupt entry %s; treating as a miss", p)
            return None
        if not isinstance(value, dict):
            log.warning("llm cache: corrupt entry %s (not an object); treating as a miss", p)
            return None
        return value

    def put(self, key: str, value: dict[str, Any]) -> bool:
        p = self.path(key)
        tmp: str | None = None
        try:
            data = json.dumps(value, ensure_ascii=False, sort_keys=True, indent=1)
            p.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{key[:12]}.", suffix=".tmp")
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, p)
            tmp = None
            return True
        except (OSError, TypeError, ValueError) as e:
            log.warning("llm cache: could not write %s (%s)", p, type(e).__name__)
            return False
        finally:
            if tmp is not None:
                try:
                    os.unlink(tmp)
                except OSError:
                    pass

    def __contains__(self, key: str) -> bool:
        return self.get(key) is not None

    def __len__(self) -> int:
        if not self.root.is_dir():
            return 0
        return sum(1 for _ in self.root.glob("??/*.json"))
