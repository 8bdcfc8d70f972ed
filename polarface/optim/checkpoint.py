"""Checkpoints: one file, written atomically (temporary file + rename), so an interrupted write
never leaves a broken checkpoint behind."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from polarface.errors import InputError


def save_checkpoint(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict:
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # a truncated or foreign file
        raise InputError(path, f"cannot read the checkpoint: {e}", expected="a polarface checkpoint") from None
