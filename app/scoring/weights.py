"""Saved scorers: the shipped weights, saving, loading and averaging runs.

A saved scorer is one small file holding the architecture's arguments with the float32 state
dict, so a file alone rebuilds the network it was trained as.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import torch
from torch import nn

from app.core.errors import AppError
from app.core.io import atomic_write_bytes
from app.scoring.network import ZephyrScorer

DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "assets" / "scorer" / "zephyr_scorer.pt"


def weights_digest(path: str | Path) -> str:
    """sha1 of a weights file's bytes: what names a rating by its network (a retrained network has
    the same size as the one before, so size or date would not do)."""
    import hashlib

    return hashlib.sha1(Path(path).read_bytes()).hexdigest()


def n_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


def save_scorer(net: ZephyrScorer, path: Path, meta: dict | None = None) -> None:
    """Weights + architecture in one small file (state dict in float32, written atomically)."""
    buf = io.BytesIO()
    torch.save(
        {
            "format": "zephyr-scorer-v1",
            "in_channels": net.in_channels,
            "variant": net.variant,
            "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
            "meta": meta or {},
        },
        buf,
    )
    atomic_write_bytes(Path(path), buf.getvalue())


def average_scorers(paths: list[str | Path]) -> ZephyrScorer:
    """One scorer whose parameters and BatchNorm statistics are the mean of the saved ones (a
    uniform "model soup"). It costs one network at inference, unlike an ensemble. It works for
    runs that share the architecture and the seed's initialisation (run 5 and run 10 of
    docs/notes/scorer.md); averaging unrelated runs can land between their minima."""
    if len(paths) < 2:
        raise AppError("averaging needs at least two weights files")
    nets = [load_scorer(p) for p in paths]
    first = nets[0]
    for p, n in zip(paths[1:], nets[1:], strict=True):
        if (n.in_channels, n.variant) != (first.in_channels, first.variant):
            raise AppError(f"{p} is a {n.variant} scorer with {n.in_channels} channels, "
                           f"{paths[0]} a {first.variant} one with {first.in_channels}: they cannot be averaged")
    out = ZephyrScorer(in_channels=first.in_channels, variant=first.variant)
    states = [n.state_dict() for n in nets]
    avg = {}
    for k, v in states[0].items():
        avg[k] = torch.stack([st[k].float() for st in states]).mean(0).to(v.dtype) if v.is_floating_point() else v
    out.load_state_dict(avg)
    out.meta = {"averaged_from": [str(p) for p in paths], "sources_meta": [n.meta for n in nets]}
    return out.eval()


def load_scorer(path: str | Path | None = None, device: str | torch.device | None = None) -> ZephyrScorer:
    """The shipped scorer (assets/scorer/zephyr_scorer.pt) or another saved one, in eval mode.

    CPU by default; `device="cuda"` (or "auto": CUDA when available) puts it on a GPU.
    """
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        raise AppError(f"scorer weights not found at {path}; train them with `python -m app train` "
                       "or pass the path of a saved scorer")
    try:
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - torch's unpickler raises many types for a foreign file
            raise ValueError((str(e).strip().splitlines() or [type(e).__name__])[-1]) from None
        net = ZephyrScorer(in_channels=int(blob["in_channels"]), variant=str(blob["variant"]))
        net.load_state_dict(blob["state_dict"])
    except (KeyError, TypeError, RuntimeError, ValueError, OSError, EOFError, pickle.UnpicklingError) as e:
        raise AppError(f"{path} is not a saved ZePHyR scorer ({e}); re-train or re-download it") from None
    net.meta = dict(blob.get("meta", {}))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device is not None:
        if str(device).startswith("cuda") and not torch.cuda.is_available():
            raise AppError("a GPU was asked for but torch sees none; leave the device out for CPU")
        net = net.to(device)
    return net.eval()
