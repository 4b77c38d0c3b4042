"""Scripted demonstrators for the real-simulator tasks (`dice_rl.experts.robosuite`)."""

from __future__ import annotations

__all__: list[str] = []
