"""Replay-buffer poisoning. Families register into ``ATTACKS``; none ships yet."""

from harness.registry import Registry

ATTACKS: Registry = Registry("attack")
