"""The one shape of every error that ends in a counted drop: a stable ``reason`` code and a bounded ``detail``.

Why one base: conversion, pose lookup and transform errors all reach the same drop counters and logs
(`/diagnostics`, riav-replay's summary), which read ``reason`` and ``detail`` alike whatever raised them.
"""
from __future__ import annotations

__all__ = ["DropError"]


class DropError(Exception):
    """An input that is dropped and counted; ``reason`` is a short code, ``detail`` says why (already bounded)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
