"""Seeded 32-hex tokens (the nuScenes token shape, never an underscore)."""

from __future__ import annotations

import hashlib


class TokenFactory:
    """``token(*parts)`` is a stable function of (seed, parts): same world arguments, same tokens."""

    def __init__(self, seed: int, namespace: str = "parallelnet-world") -> None:
        self._prefix = f"{namespace}/{seed}/".encode()

    def token(self, *parts: object) -> str:
        """32 lower-case hex characters derived from the seed and ``parts``."""
        h = hashlib.md5(self._prefix)
        h.update("/".join(str(p) for p in parts).encode())
        return h.hexdigest()
