"""Typed errors for configuration and runtime failures."""

from __future__ import annotations


class ConfigError(Exception):
    """A configuration mistake: which file, which key, what value, and why it is wrong."""

    def __init__(self, file: str, key: str, value: object, reason: str) -> None:
        self.file = str(file)
        self.key = key
        self.value = value
        self.reason = reason
        super().__init__(f"{self.file}: {key} = {value!r}: {reason}")
