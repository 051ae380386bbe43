"""Frozen submaps on disk: ``<root>/submaps/<id>/field.safetensors`` + ``meta.json`` (no pickle anywhere)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from msn_backend.submaps.config import FieldConfig
from msn_backend.submaps.field import TriPlaneField
from msn_backend.submaps.submap import Submap

FIELD = "field.safetensors"
META = "meta.json"


class SubmapStore:
    """``<root>/submaps/[<robot>-]<id>/``: one folder per submap, named by robot where there are several."""

    def __init__(self, root: str | Path, robot: str = ""):
        self.root = Path(root) / "submaps"
        self.robot = robot

    def path(self, submap_id: int) -> Path:
        return self.root / (f"{self.robot}-{submap_id:06d}" if self.robot else f"{submap_id:06d}")

    def save(self, submap: Submap) -> Path:
        """Write weights and metadata; the files are complete before they are renamed into place."""
        f = submap.field
        target = self.path(submap.id)
        target.mkdir(parents=True, exist_ok=True)
        tensors = {k: v.detach().cpu().contiguous() for k, v in f.state_dict().items()}
        save_file(tensors, str(target / (FIELD + ".tmp")))
        (target / (FIELD + ".tmp")).replace(target / FIELD)
        meta = {
            "id": submap.id,
            "robot": self.robot,
            "anchor_kf": submap.anchor_key,
            "T_world_submap": submap.T_world_submap.tolist(),
            "keyframes": submap.keyframes,
            "field": dataclasses.asdict(f.cfg),
            "center": f.center.tolist(),
            "half_extent": float(f.half_extent),
        }
        (target / (META + ".tmp")).write_text(json.dumps(meta, indent=1))
        (target / (META + ".tmp")).replace(target / META)
        return target

    def load_field(self, submap_id: int, device: str = "cpu") -> TriPlaneField:
        target = self.path(submap_id)
        if not (target / FIELD).is_file():
            raise FileNotFoundError(f"{target / FIELD}: submap {submap_id} was never offloaded here")
        meta = json.loads((target / META).read_text())
        # A field saved before submaps had a background map says nothing about it: it has none.
        field_cfg = FieldConfig(**{"background_height": 0, **meta["field"]})
        f = TriPlaneField(field_cfg, torch.tensor(meta["center"]), meta["half_extent"])
        f.load_state_dict(load_file(str(target / FIELD), device=device))
        f.requires_grad_(False)
        return f.to(device)
